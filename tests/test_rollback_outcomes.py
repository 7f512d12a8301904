"""studies/rollback_outcomes.py on a hand-made evaluation log."""
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "studies"))
import rollback_outcomes as ro  # noqa: E402


def step(rolled_back=False, failure=False, events=(), grasp_lost=False):
    return {"rolled_back": rolled_back, "failure": failure, "events": list(events), "grasp_lost": grasp_lost}


def episode(condition, index, success, steps, key_poses=None, budget=6, phase="test", slip=0.3):
    key = f"{phase}|{condition}|close_jar|0|{index}|None|None|{slip}|0.0|0.1|3.0|True|object-outliers|abc|test"
    return {"key": key, "phase": phase, "condition": condition, "task": "close_jar", "seed": 0, "episode": index,
            "success": success, "steps": steps, "key_poses": len(steps) if key_poses is None else key_poses,
            "budget": budget}


def write(tmp_path, log):
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(e) + "\n" for e in log))
    return str(path)


def test_rollbacks_are_sorted_by_what_they_undid_and_paired_with_off(tmp_path, capsys):
    log = [
        episode("off", 0, False, [step(failure=True, events=["slip"]), step()]),
        episode("off", 1, True, [step(), step(failure=True, events=["disturbance"]), step(), step()]),
        episode("off", 2, True, [step()], phase="val"),  # not a test episode: left out
        # won against off: a slip undone, then a fine step
        episode("on", 0, True, [step(True, True, ["slip"]), step()]),
        # lost against off: a false alarm, a lost grasp undone and failed again, out of budget
        episode("on", 1, False, [step(True), step(True, True, grasp_lost=True), step(failure=True), step(),
                                 step(), step()]),
    ]
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(e) + "\n" for e in log))
    (report,) = ro.main(["--episodes", write(tmp_path, log)]).values()
    on, off = report["on"], report["off"]
    assert off["episodes"] == 2 and off["success"] == 50.0 and off["undone"] == {}
    assert on["undone"] == {"slip": [1, 1], "false alarm": [1, 0], "grasp lost": [1, 0]}
    assert on["after"] == {"next step fine": 1, "next step failed": 2}  # the grasp-lost step follows the false alarm
    assert on["failed_out_of_budget"] == [1, 1]
    assert on["won_lost_vs_off"] == (1, 1)
    assert off["failed_steps"] == {"1 failed, failure": 1, "1 failed, success": 1}
    assert "rollbacks undoing slip: 1 (100 % of them in episodes that succeed)" in capsys.readouterr().out


def test_a_rollback_on_the_last_step_ends_the_episode_and_a_short_failure_is_not_out_of_budget():
    r = ro.outcomes([episode("on", 0, False, [step(), step(True, True, ["slip"])], budget=5)])
    assert r["after"] == {"episode ended": 1}
    assert r["failed_out_of_budget"] == [1, 0]


def test_each_run_in_one_log_is_reported_apart_and_the_expert_is_paired_with_its_own_off(tmp_path):
    """Two injections in one log: each setting has its own rows, and 'on' of the second is paired
    with the second's 'off' only; 'expert-on' is paired with 'expert-off'."""
    log = [episode("off", 0, False, [step()]), episode("on", 0, True, [step(True), step()]),
           episode("off", 0, False, [step()], slip=0.5), episode("on", 0, False, [step()], slip=0.5),
           episode("expert-off", 0, True, [step()], slip=0.5), episode("expert-on", 0, False, [step(True)], slip=0.5)]
    report = ro.main(["--episodes", write(tmp_path, log)])
    first, second = (report[s] for s in sorted(report))
    assert "slip 0.3" in sorted(report)[0] and "slip 0.5" in sorted(report)[1]
    assert first["on"]["won_lost_vs_off"] == (1, 0)
    assert second["on"]["won_lost_vs_off"] == (0, 0)
    assert second["expert-on"]["won_lost_vs_off"] == (0, 1)
    assert first["off"]["episodes"] == second["off"]["episodes"] == 1
