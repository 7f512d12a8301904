"""tasks.Workers: one set of spawned worker processes for many batches of jobs, jobs that start
when a result lets them (`then`), and what leaving early or a failing job does."""
from __future__ import annotations

import os
import time

import pytest

import tasks


def square(x: int) -> int:
    return x * x


def pid_of(_) -> int:
    return os.getpid()


def sleep_for(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("job 3 fails")
    return x


def follow_ups(result: int) -> list:
    """After 1 and 4 (the squares of 1 and 2) come the jobs 10 and 20; nothing after the others."""
    return {1: [10], 4: [20]}.get(result, [])


@pytest.mark.parametrize("n", [1, 2])
def test_every_job_and_every_follow_up_job_runs_once(n):
    with tasks.Workers(n) as workers:
        results = list(workers.run(square, [1, 2, 3], then=follow_ups))
    assert sorted(results) == [1, 4, 9, 100, 400]
    if n == 1:  # here, in order, each follow-up after the job that let it start
        assert results == [1, 4, 9, 100, 400]


def test_one_set_of_workers_serves_every_batch():
    with tasks.Workers(2) as workers:
        first = set(workers.run(pid_of, range(8)))
        second = set(workers.run(pid_of, range(8)))
    assert os.getpid() not in first and len(first | second) <= 2


def test_ordered_runs_keep_the_jobs_order():
    with tasks.Workers(2) as workers:
        assert list(workers.run(square, list(range(10)), ordered=True)) == [x * x for x in range(10)]


def test_a_failing_job_raises_here_and_leaving_early_stops_the_workers():
    with tasks.Workers(2) as workers:
        with pytest.raises(ValueError, match="job 3 fails"):
            list(workers.run(fail_on_three, [1, 2, 3, 4]))
        assert workers.pool is None  # stopped, with the jobs still running
        for _ in workers.run(square, [1, 2, 3]):
            break
        assert workers.pool is None
        assert sorted(workers.run(square, [1, 2])) == [1, 4]  # and started again for the next batch


def test_idle_workers_are_closed_and_busy_ones_killed():
    """Idle, the pool is closed (its workers finish and exit; Pool.terminate's teardown can hang
    on an idle pool); with a job still running when the `with` block ends, it is killed at once."""
    with tasks.Workers(2) as workers:
        assert sorted(workers.run(square, [1, 2])) == [1, 4]
        pool, calls = workers.pool, []
        pool.terminate = lambda: calls.append("terminate")
    assert calls == [] and workers.pool is None
    assert all(p.exitcode == 0 for p in pool._pool)
    start = time.monotonic()
    with tasks.Workers(2) as workers:
        run = workers.run(sleep_for, [0.0, 60.0])
        assert next(run) == 0.0  # the 60-second job is still running as the block ends
    assert workers.pool is None and time.monotonic() - start < 30
