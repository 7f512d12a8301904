"""The report writer against hand-made episode records: every cell of Tables 1-5, the detection and
failure-kind tables of studies/failure_detection.py (a study's tables in the same report), the
averages and the summary lines of results.md and results.csv, each against a value this file
computes from the records with plain Python (and the headline cells also written out by hand),
never with evaluate.py's own functions."""
from __future__ import annotations

import csv
import itertools
import math
import re
import statistics
import sys
from pathlib import Path

import pytest

import evaluate

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
import failure_detection  # noqa: E402

SEEDS = [0, 1]
TABLE1 = ["close_jar", "sweep_to_dustpan", "slide_block_to_target"]  # Screw, Tools, Tools
TABLE2 = ["phone_on_base"]
NAMES = TABLE1 + TABLE2
ROWS = ["off", "on", "oracle", "expert-off", "expert-on", "peract-off"]  # peract: a baseline checkpoint
CATEGORY = {"close_jar": "Screw", "sweep_to_dustpan": "Tools", "slide_block_to_target": "Tools"}

SUCCESS = {  # (row, task): (seed 0's four test episodes, seed 1's four), 1 = success
    ("off", "close_jar"): ("1100", "1000"),
    ("off", "sweep_to_dustpan"): ("1111", "1110"),
    ("off", "slide_block_to_target"): ("0000", "1000"),
    ("off", "phone_on_base"): ("0000", "0100"),
    ("on", "close_jar"): ("1110", "1100"),
    ("on", "sweep_to_dustpan"): ("1111", "1111"),
    ("on", "slide_block_to_target"): ("1000", "1000"),
    ("on", "phone_on_base"): ("1000", "0100"),
    ("oracle", "close_jar"): ("1111", "1110"),
    ("oracle", "sweep_to_dustpan"): ("1111", "1111"),
    ("oracle", "slide_block_to_target"): ("1110", "1000"),
    ("oracle", "phone_on_base"): ("1100", "1100"),
    ("expert-off", "close_jar"): ("1110", "1111"),
    ("expert-off", "sweep_to_dustpan"): ("1100", "1110"),
    ("expert-off", "slide_block_to_target"): ("1000", "0000"),
    ("expert-off", "phone_on_base"): ("1111", "1110"),
    ("expert-on", "close_jar"): ("1111", "1111"),
    ("expert-on", "sweep_to_dustpan"): ("1110", "1110"),
    ("expert-on", "slide_block_to_target"): ("1110", "1000"),
    ("expert-on", "phone_on_base"): ("1111", "1111"),
    ("peract-off", "close_jar"): ("1000", "0000"),
    ("peract-off", "sweep_to_dustpan"): ("1110", "1100"),
    ("peract-off", "slide_block_to_target"): ("0000", "0000"),
    ("peract-off", "phone_on_base"): ("0000", "1000"),
}
ROLLBACKS = {("on", "close_jar", 0, 0): 2, ("on", "close_jar", 1, 3): 1, ("on", "phone_on_base", 0, 1): 3,
             ("oracle", "sweep_to_dustpan", 0, 0): 1}  # (row, task, seed, episode): rollbacks; the rest none
DETECTOR_KEYS = ["eq8", "visible_outliers", "d_free", "visible_outliers_free", "object_outliers",
                 "object_outliers_free"]  # failure_detection.DETECTOR_ROWS' order
SCALE = dict(zip(DETECTOR_KEYS, [0.001, 0.01, 0.002, 0.02, 0.025, 0.03]))  # each detector's validation d = k x this
TAU = 0.45  # Algorithm 1's tau, given; the detector used is object-outliers


def step(d: dict, failure: bool, events=(), grasp_lost=False, policy=None) -> dict:
    s = {**d, "d": d["object_outliers"], "failure": failure, "events": list(events), "grasp_lost": grasp_lost,
         "rolled_back": False}
    if policy is not None:  # (policy_failure, expert_could_finish, expert_can_finish)
        s["policy_failure"], s["expert_could_finish"], s["expert_can_finish"] = policy
    return s


def scores(*columns) -> list[dict]:
    """One dict per step from one list of scores per detector (DETECTOR_KEYS' order)."""
    return [dict(zip(DETECTOR_KEYS, row)) for row in zip(*columns)]


# The learned policy's uncorrected steps (on off's close_jar episodes): 2 injected failures in 6.
POLICY_SCORES = scores([0.03, 0.025, 0.021, 0.005, 0.0, 0.002],  # eq8, threshold 0.019
                       [0.5, 0.15, 0.1, 0.1, 0.0, 0.0],  # visible_outliers, threshold 0.19
                       [0.05, 0.001, 0.002, 0.045, 0.003, 0.0],  # d_free, 0.038
                       [0.1, 0.2, 0.5, 0.6, 0.0, 0.1],  # visible_outliers_free, 0.38
                       [0.9, 0.6, 0.7, 0.4, 0.2, 0.1],  # object_outliers, tau 0.45 (used)
                       [0.6, 0.0, 0.0, 0.7, 0.58, 0.0])  # object_outliers_free, 0.57
POLICY_STEPS = [step(POLICY_SCORES[0], True, ["slip"], grasp_lost=True, policy=(True, True, False)),
                step(POLICY_SCORES[1], False, policy=(False, True, True)),
                step(POLICY_SCORES[2], True, ["disturbance"], policy=(True, True, True)),  # closed on nothing
                step(POLICY_SCORES[3], False, policy=(True, True, False)),
                step(POLICY_SCORES[4], False, policy=(False, False, False)),
                step(POLICY_SCORES[5], False, policy=(False, True, True))]
EXPERT_SCORES = scores([0.01, 0.05, 0.0, 0.03], [0.3, 0.2, 0.0, 0.1], [0.0, 0.04, 0.01, 0.0],
                       [0.4, 0.1, 0.2, 0.0], [0.2, 0.8, 0.1, 0.6], [0.0, 0.6, 0.0, 0.0])
EXPERT_STEPS = [step(EXPERT_SCORES[0], False), step(EXPERT_SCORES[1], True, ["pose_noise"]),
                step(EXPERT_SCORES[2], False), step(EXPERT_SCORES[3], False)]
STEPS = {("off", "close_jar", 0, 0): POLICY_STEPS[:3], ("off", "close_jar", 0, 1): POLICY_STEPS[3:5],
         ("off", "close_jar", 1, 0): POLICY_STEPS[5:], ("expert-off", "close_jar", 0, 0): EXPERT_STEPS}
VAL_STEPS = [step({key: k * SCALE[key] for key in DETECTOR_KEYS}, False) for k in range(1, 21)]
THRESHOLD = {key: 19 * SCALE[key] for key in DETECTOR_KEYS} | {"object_outliers": TAU}  # one of 20 steps above

SWEEP_SUCCESS = {0.3: {"on": "11010010", "expert-on": "11111110"},  # tau: row: episodes 0-1 of the four tasks
                 0.7: {"on": "10000010", "expert-on": "11101110"}}
SWEEP_EPISODES = 2
PERTURBED_SUCCESS = {"light_color": {("off", "close_jar"): "10", ("on", "close_jar"): "11",
                                     ("off", "sweep_to_dustpan"): "01", ("on", "sweep_to_dustpan"): "00"},
                     "table_color": {("off", "close_jar"): "00", ("on", "close_jar"): "01",
                                     ("off", "sweep_to_dustpan"): "11", ("on", "sweep_to_dustpan"): "10"}}


def record(row, task, seed, episode, success, **extra) -> dict:
    key = (row, task, seed, episode)
    return {"condition": row, "task": task, "seed": seed, "episode": episode, "success": bool(success),
            "rollbacks": ROLLBACKS.get(key, 0), "steps": STEPS.get(key, []), "wall_s": 2.0, **extra}


def episode_records() -> list[dict]:
    return [record(row, task, seed, i, int(c)) for (row, task), per_seed in SUCCESS.items()
            for seed, episodes in zip(SEEDS, per_seed) for i, c in enumerate(episodes)]


def sweep_records() -> list:
    return [(tau, [record(row, NAMES[n // 2], 0, n % 2, int(c)) for row, s in rows.items() for n, c in enumerate(s)])
            for tau, rows in SWEEP_SUCCESS.items()]


def perturbed_records() -> list:
    return [(p, [record(row, task, 0, i, int(c)) for (row, task), s in cells.items() for i, c in enumerate(s)])
            for p, cells in PERTURBED_SUCCESS.items()]


# ----------------------------------------------------------------------------------------------
# What the report should say, from the records with plain Python
# ----------------------------------------------------------------------------------------------

def rate(episodes: str) -> float:
    return 100.0 * episodes.count("1") / len(episodes)


def per_seed(row, task) -> list[float]:
    return [rate(e) for e in SUCCESS[(row, task)]]


def task_cell(row, task) -> float:
    return statistics.mean(per_seed(row, task))


def average(row, group) -> tuple[float, float, float]:
    """(mean over tasks and seeds, population std over seeds of the per-seed mean over tasks, best seed)."""
    seed_means = [statistics.mean(per_seed(row, t)[k] for t in group) for k in range(len(SEEDS))]
    return statistics.mean(seed_means), statistics.pstdev(seed_means), max(seed_means)


def average_text(row, group) -> str:
    m, s, best = average(row, group)
    return f"{m:.1f}+-{s:.1f} (best {best:.1f})"


def category_cell(row, category) -> float | None:
    cells = [task_cell(row, t) for t in TABLE1 if CATEGORY[t] == category]
    return statistics.mean(cells) if cells else None


def hand_precision_recall(flags, labels) -> tuple[float, float]:
    tp = sum(f and y for f, y in zip(flags, labels))
    return 100.0 * tp / sum(flags), 100.0 * tp / sum(labels)


def hand_auroc(s, labels) -> float:
    pos = [x for x, y in zip(s, labels) if y]
    neg = [x for x, y in zip(s, labels) if not y]
    return sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg)) / (len(pos) * len(neg))


def mean_se(successes: list) -> tuple[float, float]:
    x = [100.0 * v for v in successes]
    return statistics.mean(x), statistics.stdev(x) / math.sqrt(len(x))


# ----------------------------------------------------------------------------------------------
# The report, written once, read back as tables
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    args = evaluate.Args(checkpoint="ckpt.pt", baselines="peract=peract.pt", tasks=",".join(NAMES),
                         episodes=4, seeds="0,1", tau=TAU, sweep_episodes=SWEEP_EPISODES,
                         perturbation_episodes=2, workers=2, out=str(out), slip_prob=0.3, disturbance_prob=0.1)
    evaluate.WALL_BY_PHASE.clear()
    summary = evaluate.write_reports(args, NAMES, SEEDS, ROWS, TAU, VAL_STEPS, "given", episode_records(),
                                     sweep_records(), perturbed_records(), 90.0,
                                     tables=[failure_detection.detection_tables])
    md = (out / "results.md").read_text()
    with open(out / "results.csv", newline="") as f:
        rows_csv = list(csv.DictReader(f))
    return md, rows_csv, summary


def table(md: str, title_start: str) -> tuple[str, list[list[str]]]:
    """(the title line, the body rows as cell lists) of the markdown table under the section whose
    title starts with `title_start` (or of the first table after a paragraph that starts so)."""
    at = md.index(title_start)
    title = md[at:].split("\n", 1)[0]
    lines = [line for line in md[at:].split("\n\n", 2)[1].splitlines()]
    assert lines[1].startswith("|---"), lines
    return title, [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]


def by_first(rows) -> dict:
    return {r[0]: r[1:] for r in rows}


def fmt(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def csv_rows(rows_csv, **match) -> list[dict]:
    return [r for r in rows_csv if all(r[k] == str(v) for k, v in match.items())]


# ----------------------------------------------------------------------------------------------
# Tables 1 and 2, and their averages
# ----------------------------------------------------------------------------------------------

def test_table_1_cells_are_each_tasks_mean_over_seeds_and_the_average_column_is_by_seed(report):
    md, _, _ = report
    _, rows = table(md, "## Table 1")
    rows = by_first(rows)
    assert list(rows) == ROWS
    for row in ROWS:
        assert rows[row] == [fmt(task_cell(row, t)) for t in TABLE1] + [average_text(row, TABLE1)], row
    # written out: off's seeds average (50+100+0)/3 = 50.0 and (25+75+25)/3 = 41.7
    assert rows["off"] == ["37.5", "87.5", "12.5", "45.8+-4.2 (best 50.0)"]
    assert rows["on"] == ["62.5", "100.0", "25.0", "62.5+-4.2 (best 66.7)"]
    assert rows["oracle"] == ["87.5", "100.0", "50.0", "79.2+-12.5 (best 91.7)"]
    assert rows["peract-off"] == ["12.5", "62.5", "0.0", "25.0+-8.3 (best 33.3)"]


def test_table_2_holds_only_table_2s_tasks_with_their_own_average(report):
    md, _, _ = report
    _, rows = table(md, "## Table 2")
    rows = by_first(rows)
    for row in ROWS:
        assert rows[row] == [fmt(task_cell(row, "phone_on_base")), average_text(row, TABLE2)], row
    assert rows["off"] == ["12.5", "12.5+-12.5 (best 25.0)"]
    assert rows["expert-off"] == ["87.5", "87.5+-12.5 (best 100.0)"]


def test_tables_1_and_2_in_the_csv_give_each_task_and_seed(report):
    _, rows_csv, _ = report
    for number, group in (("1", TABLE1), ("2", TABLE2)):
        for row in ROWS:
            for task in group:
                for seed, value in zip(SEEDS, per_seed(row, task)):
                    (hit,) = csv_rows(rows_csv, table=number, condition=row, task=task, seed=seed)
                    assert float(hit["success"]) == value, (number, row, task, seed)
    assert len(csv_rows(rows_csv, table="1")) == len(ROWS) * len(TABLE1) * len(SEEDS)
    assert len(csv_rows(rows_csv, table="2")) == len(ROWS) * len(TABLE2) * len(SEEDS)


# ----------------------------------------------------------------------------------------------
# Table 3 and the summary lines
# ----------------------------------------------------------------------------------------------

CATEGORIES = ["Planning", "Long", "Tools", "Motion", "Screw", "Occlusion"]


def test_table_3_cells_are_the_mean_over_a_categorys_tasks_of_each_tasks_mean_over_seeds(report):
    md, rows_csv, _ = report
    _, rows = table(md, "## Table 3")
    rows = by_first(rows)
    for row in ROWS:
        assert rows[row] == [fmt(category_cell(row, c)) for c in CATEGORIES] + [average_text(row, TABLE1)], row
        for c in ("Tools", "Screw"):
            (hit,) = csv_rows(rows_csv, table="3", condition=row, task=c)
            assert float(hit["success"]) == category_cell(row, c)
    assert rows["off"] == ["-", "-", "50.0", "-", "37.5", "-", "45.8+-4.2 (best 50.0)"]  # Tools (87.5+12.5)/2
    assert rows["expert-on"] == ["-", "-", "62.5", "-", "100.0", "-", "75.0+-8.3 (best 83.3)"]


def test_what_self_correction_adds_is_on_minus_off_of_the_average(report):
    md, _, summary = report
    policy = average("on", TABLE1)[0] - average("off", TABLE1)[0]
    expert = average("expert-on", TABLE1)[0] - average("expert-off", TABLE1)[0]
    assert f"Self-correction adds {policy:+.1f} points of average success to the learned policy." in md
    assert f"Self-correction adds {expert:+.1f} points of average success to the scripted expert's plan." in md
    assert "Self-correction adds +16.7 points of average success to the learned policy." in md  # 62.5 - 45.8
    assert "Self-correction adds +20.8 points" in md  # 75.0 - 54.2
    for row in ROWS:
        assert summary[row] == pytest.approx(average(row, TABLE1)[0])


def test_the_rollback_lines_count_rollbacks_episodes_and_their_successes_over_every_task(report):
    md, _, _ = report
    for row in ("on", "oracle", "expert-on"):
        runs = [r for r in episode_records() if r["condition"] == row]
        fired = [r["success"] for r in runs if r["rollbacks"]]
        share = fmt(100.0 * sum(fired) / len(fired)) if fired else "-"
        assert (f"`{row}` rolled back {sum(r['rollbacks'] for r in runs)} times in {len(runs)} test episodes "
                f"({len(fired)} episodes had a rollback, {share} % of them succeeded).") in md
    # written out: on's close_jar seed 0 episode 0 succeeded; its other two did not
    assert "`on` rolled back 6 times in 32 test episodes (3 episodes had a rollback, 33.3 % of them succeeded)." in md
    assert "`expert-on` rolled back 0 times in 32 test episodes (0 episodes had a rollback, - % of them" in md
    assert "`off` rolled back" not in md and "`peract-off` rolled back" not in md


# ----------------------------------------------------------------------------------------------
# Failure detection
# ----------------------------------------------------------------------------------------------

LABELS = list(dict(failure_detection.DETECTOR_ROWS).values())


def detection_rows(steps, label_key) -> list[list[str]]:
    labels = [s[label_key] for s in steps]
    rows = []
    for key, label in zip(DETECTOR_KEYS, LABELS):
        precision, recall = hand_precision_recall([s[key] > THRESHOLD[key] for s in steps], labels)
        rows.append([label + (" (used)" if key == "object_outliers" else ""), f"{THRESHOLD[key]:.3g}",
                     fmt(precision), fmt(recall), f"{hand_auroc([s[key] for s in steps], labels):.3f}"])
    return rows


def test_the_injected_failure_table_of_each_actor_scores_every_detector_at_its_threshold(report):
    md, rows_csv, summary = report
    for title, steps, prefix in (("## Failure detection, learned policy", POLICY_STEPS, ""),
                                 ("## Failure detection, scripted expert", EXPERT_STEPS, "expert-")):
        head, rows = table(md, title)
        failures = sum(s["failure"] for s in steps)
        assert head.endswith(f"({failures} failures in {len(steps)} key-pose steps)")
        assert rows == detection_rows(steps, "failure"), title
        for (key, _), row in zip(failure_detection.DETECTOR_ROWS, rows):
            (hit,) = csv_rows(rows_csv, table="detection", condition=prefix + key)
            assert [hit["precision"], hit["recall"], hit["auroc"]] == row[2:]
            assert float(hit["tau"]) == pytest.approx(THRESHOLD[key])
        assert summary[prefix + "auroc"] == pytest.approx(hand_auroc([s["object_outliers"] for s in steps],
                                                                     [s["failure"] for s in steps]))
    _, rows = table(md, "## Failure detection, learned policy")
    # written out: eq8 flags steps 1-3 (> 0.019), two of them failed, both failures flagged
    assert rows[0] == ["foresight, Eq. (8) Chamfer (m^2)", "0.019", "66.7", "100.0", "0.875"]
    assert rows[1][2:] == ["100.0", "50.0", "0.812"]  # visible outliers: only step 1 over 0.19; AUROC 6.5 / 8
    assert rows[4][:2] == ["foresight, the largest visible outlier share of one object (not Eq. 8) (used)", "0.45"]


def test_the_policy_failure_table_counts_the_lost_and_the_empty_grasps_and_scores_every_detector(report):
    md, rows_csv, summary = report
    head, rows = table(md, "## Detecting the learned policy's own failures")
    failed = sum(s["policy_failure"] for s in POLICY_STEPS)
    lost = sum(s["expert_could_finish"] and not s["expert_can_finish"] for s in POLICY_STEPS)
    assert (failed, lost) == (3, 2)
    assert f"{failed} of {len(POLICY_STEPS)} key-pose steps failed; after {lost} the expert could no longer " \
           f"finish, {failed - lost} closed the hand on nothing" in head
    assert rows == detection_rows(POLICY_STEPS, "policy_failure")
    for (key, _), row in zip(failure_detection.DETECTOR_ROWS, rows):
        (hit,) = csv_rows(rows_csv, table="policy_detection", condition=key)
        assert [hit["precision"], hit["recall"], hit["auroc"]] == row[2:]
    assert "Detecting the scripted expert's own failures" not in md  # its steps carry no such label
    assert summary["policy_auroc"] == pytest.approx(hand_auroc([s["object_outliers"] for s in POLICY_STEPS],
                                                               [s["policy_failure"] for s in POLICY_STEPS]))


def test_the_failure_kind_table_scores_each_kinds_steps_against_the_correct_ones(report):
    md, _, _ = report
    learned = md.index("## Failure detection, learned policy")
    section = md[learned:md.index("## Failure detection, scripted expert")]
    correct = [s for s in POLICY_STEPS if not s["failure"]]
    _, rows = table(section, "AUROC by kind of failure")
    assert section[section.index("AUROC by kind"):].startswith(
        f"AUROC by kind of failure (its steps against the {len(correct)} correct ones)")
    expected = []
    for kind, hit in (("slip", [POLICY_STEPS[0]]), ("disturbance", [POLICY_STEPS[2]]),
                      ("grasp_lost", [POLICY_STEPS[0]])):  # no step had pose noise
        labels = [1] * len(hit) + [0] * len(correct)
        expected.append([kind, str(len(hit))] + [f"{hand_auroc([s[k] for s in hit + correct], labels):.3f}"
                                                 for k in DETECTOR_KEYS])
    assert rows == expected
    assert rows[0][2] == "1.000" and rows[1][2] == "0.750"  # eq8: 0.03 over all four; 0.021 over three
    _, rows = table(md[md.index("## Failure detection, scripted expert"):], "AUROC by kind of failure")
    assert [r[:2] for r in rows] == [["pose_noise", "1"]]


# ----------------------------------------------------------------------------------------------
# Tables 5 and 4
# ----------------------------------------------------------------------------------------------

def test_table_5_gives_each_swept_rows_success_and_error_per_tau_and_the_uncorrected_level_of_seed_0(report):
    md, rows_csv, _ = report
    head, rows = table(md, "## Table 5")
    assert f"({SWEEP_EPISODES} episodes per task, seed 0;" in head
    assert rows[:-1] == [[f"{tau:.3g}"] + [f"{fmt(m)} +- {fmt(e)}" for m, e in
                                           (mean_se([int(c) for c in row_success[r]]) for r in ("on", "expert-on"))]
                         for tau, row_success in SWEEP_SUCCESS.items()]
    level = {row: 100.0 * statistics.mean(int(SUCCESS[(row, t)][0][i]) for t in NAMES for i in range(SWEEP_EPISODES))
             for row in ("off", "expert-off")}
    assert rows[-1] == ["without correction (off, expert-off)", fmt(level["off"]), fmt(level["expert-off"])]
    assert rows[-1][1:] == ["50.0", "87.5"]  # seed 0's first two episodes; seed 1's would give 62.5 and 75.0
    assert rows[0][1] == "50.0 +- 18.9"  # 4 of 8; sample std 0.535 / sqrt(8)
    for tau, row_success in SWEEP_SUCCESS.items():
        for r in ("on", "expert-on"):
            (hit,) = csv_rows(rows_csv, table="5", condition=r, tau=tau)
            assert float(hit["success"]) == mean_se([int(c) for c in row_success[r]])[0]


def test_table_4_gives_each_perturbation_and_cell_below_the_unperturbed_mean_over_seeds(report):
    md, rows_csv, _ = report
    head, rows = table(md, "## Table 4")
    assert "(2 episodes per cell, seed 0)" in head
    cols = [("off", "close_jar"), ("on", "close_jar"), ("off", "sweep_to_dustpan"), ("on", "sweep_to_dustpan")]
    assert rows[0] == ["none (Table 1's test episodes)"] + [fmt(task_cell(r, t)) for r, t in cols]
    assert rows[0][1:] == ["37.5", "62.5", "87.5", "100.0"]
    for row, (p, cells) in zip(rows[1:], PERTURBED_SUCCESS.items()):
        assert row == [p] + [fmt(rate(cells[c])) for c in cols], p
        for r, t in cols:
            (hit,) = csv_rows(rows_csv, table="4", condition=f"{r} {p}", task=t)
            assert float(hit["success"]) == rate(cells[(r, t)])
    assert rows[1] == ["light_color", "50.0", "100.0", "50.0", "0.0"]
    assert len(rows) == 1 + len(PERTURBED_SUCCESS)


# ----------------------------------------------------------------------------------------------
# The header and the wall-time line
# ----------------------------------------------------------------------------------------------

def test_the_header_names_the_checkpoint_the_protocol_the_tau_and_every_row(report):
    md, _, _ = report
    assert md.startswith("# Evaluation of ckpt.pt\n")
    assert "Test episodes: 4 per task x seeds [0, 1]; failure injection: slip 0.3, pose noise 0.0 m, " \
           "disturbance 0.1;" in md
    assert "Detector d: object-outliers; tau = 0.45 share of an object's points (given)." in md
    legend = md[md.index("Rows: "):].split("\n", 1)[0]
    assert re.findall(r"`([\w-]+)`:", legend) == ROWS
    assert "`peract-off`: the baseline checkpoint peract.pt without self-correction" in legend


def test_the_wall_time_line_counts_every_episode_of_the_report(report):
    md, _, _ = report
    n = len(episode_records()) + sum(len(rs) for _, rs in sweep_records()) + sum(len(rs) for _, rs in perturbed_records())
    assert n == 192 + 32 + 16
    assert f"Wall time 1.5 min for the episodes run now; 2.0 s per test episode in a worker, 60.0 episodes per " \
           f"minute with 2 workers ({n} episodes in all, of which copies not run twice: 0 episodes without " \
           f"self-correction whose twin with it never rolled back, 0 with the simulator's truth as d where no step " \
           f"failed without it, and 0 with self-correction whose every step a run at another tau decided alike)." in md


def test_the_wall_time_line_counts_each_kind_of_copy_and_the_speed_of_the_episodes_run():
    """Copies (records with `repeats`) are counted by kind: an uncorrected row's copy of its twin,
    the truth row's copy of the uncorrected run, and a corrected row's copy of a run at another
    tau; the speed is that of the test episodes that ran (3 s and 5 s in a worker: 4.0 s each,
    2 / 8 s x 60 x 2 workers = 30 a minute)."""
    args = evaluate.parse_args(["--workers", "2", "--out", "runs/unused"])
    ran = [record("on", "close_jar", 0, 0, True, wall_s=3.0), record("off", "close_jar", 0, 1, False, wall_s=5.0)]
    test = ran + [record("off", "close_jar", 0, 0, True, wall_s=3.0, repeats="k0"),
                  record("oracle", "close_jar", 0, 0, True, wall_s=3.0, repeats="k0")]
    sweep = [(0.5, [record("on", "close_jar", 0, 0, True, wall_s=3.0, repeats="k0"),
                    record("on", "close_jar", 0, 1, False, wall_s=3.0, repeats="k1")])]
    evaluate.WALL_BY_PHASE.clear()
    line = evaluate.wall_lines(args, test, sweep, [], 90.0)[0]
    assert line == ("Wall time 1.5 min for the episodes run now; 4.0 s per test episode in a worker, 30.0 episodes per "
                    "minute with 2 workers (6 episodes in all, of which copies not run twice: 1 episodes without "
                    "self-correction whose twin with it never rolled back, 1 with the simulator's truth as d where no "
                    "step failed without it, and 2 with self-correction whose every step a run at another tau decided "
                    "alike).\n")
