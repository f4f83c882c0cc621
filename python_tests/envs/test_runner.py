"""EpisodePool: crashes, exceptions and hangs become failed jobs; the other jobs still run."""

from __future__ import annotations

import os
import signal
import time

import pytest

from mode.envs.runner import EpisodePool, WorkerStartError


def run_all(pool):
    with pool:
        return {idx: (result, error) for idx, _, result, error in pool.results()}


def test_faults_are_recorded_and_the_run_goes_on():
    pool = EpisodePool("faulty_episodes:make_faulty", workers=2, timeout_s=4.0)
    kinds = ["ok", "raise", "ok", "crash", "ok", "hang", "ok", "ok"]
    for i, kind in enumerate(kinds):
        pool.submit({"kind": kind, "value": i})
    out = run_all(pool)
    assert sorted(out) == list(range(len(kinds)))
    for i, kind in enumerate(kinds):
        result, error = out[i]
        if kind == "ok":
            assert error is None and result["value"] == 2 * i
        else:
            assert result is None
    assert "RuntimeError: simulator exploded" in out[1][1]
    assert "worker crashed" in out[3][1]
    assert "timeout" in out[5][1]
    # the crashed and the hung workers were replaced: later jobs ran in new processes
    assert len({out[i][0]["pid"] for i, k in enumerate(kinds) if k == "ok"}) >= 2


def test_many_crashes_do_not_stall_the_other_workers():
    # A shared result queue hung here about once in ten runs on a loaded machine: a worker that
    # crashed while its queue feeder held the write lock blocked every other worker for good.
    pool = EpisodePool("faulty_episodes:make_faulty", workers=2, timeout_s=60.0)
    kinds = ["ok", "crash"] * 5 + ["unpicklable", "ok"]
    for i, kind in enumerate(kinds):
        pool.submit({"kind": kind, "value": i})
    out = run_all(pool)
    assert sorted(out) == list(range(len(kinds)))
    assert all(out[i][0]["value"] == 2 * i for i, k in enumerate(kinds) if k == "ok")
    assert all("worker crashed" in out[i][1] for i, k in enumerate(kinds) if k == "crash")
    assert out[10][0] is None and "result could not be sent" in out[10][1]


def test_jobs_submitted_while_iterating_run():
    pool = EpisodePool("faulty_episodes:make_faulty", workers=1)
    pool.submit({"kind": "ok", "value": 1})
    seen = []
    with pool:
        for idx, job, result, error in pool.results():
            seen.append(result["value"])
            if job["value"] < 4:
                pool.submit({"kind": "ok", "value": job["value"] + 1})
    assert seen == [2, 4, 6, 8]


def test_a_worker_that_dies_while_idle_is_replaced():
    pool = EpisodePool("faulty_episodes:make_faulty", workers=1, timeout_s=60.0)
    pool.submit({"kind": "ok", "value": 1})
    pids = []
    with pool:
        for idx, job, result, error in pool.results():
            assert error is None
            pids.append(result["pid"])
            if idx == 0:                       # kill the worker while it has no job
                os.kill(result["pid"], signal.SIGKILL)
                pool.submit({"kind": "ok", "value": 2})
    assert len(pids) == 2 and pids[0] != pids[1]


class KillsItsReader:
    """Unpickling this calls os._exit(5): the worker dies as the job arrives, before it begins."""

    def __reduce__(self):
        return os._exit, (5,)


def test_a_job_that_kills_its_worker_before_it_begins_fails_after_one_retry():
    pool = EpisodePool("faulty_episodes:make_faulty", workers=1, timeout_s=60.0)
    pool.submit({"kind": "ok", "value": 0, "payload": KillsItsReader()})
    pool.submit({"kind": "ok", "value": 1})
    out = run_all(pool)
    assert out[0][0] is None
    assert "worker crashed (exit code 5) before it began the job" in out[0][1]
    assert out[1] == ({"value": 2, "pid": out[1][0]["pid"]}, None)


def test_in_process_mode_records_exceptions():
    pool = EpisodePool("faulty_episodes:make_faulty", workers=0)
    pool.submit({"kind": "raise", "value": 0})
    pool.submit({"kind": "ok", "value": 5})
    out = run_all(pool)
    assert out[0][1].startswith("RuntimeError") and out[1][0]["value"] == 10


@pytest.mark.parametrize("factory, options, reason", [
    ("make_broken", {}, "no policy here"),                       # the factory raises
    ("make_stuck", {"start_timeout_s": 5.0}, "not ready after 5 s"),
    ("make_dying", {"workers": 2}, "exited with code 3 before it was ready"),
])
def test_a_worker_that_cannot_start_is_fatal_with_its_reason_not_a_hang(factory, options, reason):
    options = {"workers": 1, "timeout_s": 3600, **options}
    pool = EpisodePool(f"faulty_episodes:{factory}", **options)
    pool.submit({"kind": "ok", "value": 0})
    t0 = time.monotonic()
    with pytest.raises(WorkerStartError, match=reason):
        run_all(pool)
    assert time.monotonic() - t0 < 200          # well before the job timeout and start timeout
