"""AsyncPolicy: the timeline of chunks, each joining mode against a hand computation, the
synchronous policy's actions when nothing overlaps, failures surfaced, no thread left behind."""

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import mode
from mode.inference import AsyncPolicy, AsyncPolicyError
from policy_fixtures import TASKS, make_file, tiny_policy

T = 6


class Recorder:
    """A policy whose chunk computed from the observation of step s is 100 * s + j at index j;
    it records the steps it was asked about (and can be slowed down or made to fail)."""

    def __init__(self, n_action_steps=T, delay_s=0.0, fail_at=None):
        self.config = SimpleNamespace(model=SimpleNamespace(action_horizon=T),
                                      n_action_steps=n_action_steps)
        self.delay_s, self.fail_at, self.asked = delay_s, fail_at, []
        self.threads = set()

    def predict_action_chunk(self, obs, noise=None):
        s = int(obs["step"][0])
        self.asked.append(s)
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay_s)
        if s == self.fail_at:
            raise RuntimeError("simulated sensor decoder crash")
        return (100.0 * s + torch.arange(T, dtype=torch.float32)).unsqueeze(-1)   # [T, 1]


def run(runner, steps):
    return [float(runner.select_action({"step": np.array([t], np.float64)})) for t in range(steps)]


def mode_threads():
    return [t for t in threading.enumerate() if t.name.startswith("mode-async")]


def test_switch_timeline_by_hand():
    # n = 3, lead = 2: chunk k is asked at 3k - 2 and acts at 3k, 3k+1, 3k+2 with indices 2..4.
    with AsyncPolicy(Recorder(), n_action_steps=3, lead=2, on_late="wait") as runner:
        got = run(runner, 9)
    assert got == [0, 1, 2, 102, 103, 104, 402, 403, 404]
    # The request of step 7 is in flight at close(): cancelled if its thread had not begun it.
    assert runner.policy.asked in ([0, 1, 4], [0, 1, 4, 7])
    assert all(name.startswith("mode-async") for name in runner.policy.threads)


def test_seam_marks_each_takeover_for_the_runner_and_the_action_queue():
    # Switch, n = 3, lead = 2: chunks take over at steps 3 and 6 (the timeline above).
    with AsyncPolicy(Recorder(), n_action_steps=3, lead=2, on_late="wait") as runner:
        seams = []
        for t in range(9):
            runner.select_action({"step": np.array([t], np.float64)})
            seams.append(runner.seam)
    assert seams == [False, False, False, True, False, False, True, False, False]
    # The synchronous queue with 4 actions per chunk: new chunks at 4 and 8, not at 0.
    queue = mode.inference.ActionQueue()
    queue.n_action_steps = 4
    queue.predict_action_chunk = lambda obs, noise=None: torch.zeros(T, 1)
    queue.reset()
    marks = []
    for t in range(9):
        queue.select_action({})
        marks.append(queue.seam)
    assert marks == [t in (4, 8) for t in range(9)]
    queue.reset()
    queue.select_action({})
    assert not queue.seam                      # a new episode starts without a seam


def test_lead_zero_switch_equals_the_action_queue():
    policy = Recorder(n_action_steps=4)
    with AsyncPolicy(policy, lead=0, on_late="wait") as runner:
        got = run(runner, 10)
    assert got == [0, 1, 2, 3, 400, 401, 402, 403, 800, 801] and runner.n_action_steps == 4


def test_ensemble_weights_by_hand():
    m = 0.5
    with AsyncPolicy(Recorder(), n_action_steps=2, lead=1, join="ensemble", ensemble_decay=m,
                     on_late="wait") as runner:
        got = run(runner, 6)
    # Chunks: from step 0 (acts from 0), 1 (from 2), 3 (from 4), 5 (from 6): at step t the mean
    # over every chunk covering t, oldest weighted exp(0), the next exp(-m), ...
    def mean(values):
        w = [math.exp(-m * i) for i in range(len(values))]
        return sum(wi * v for wi, v in zip(w, values)) / sum(w)
    a = lambda s, t: 100 * s + (t - s)  # noqa: E731
    expect = [a(0, 0), a(0, 1), mean([a(0, 2), a(1, 2)]), mean([a(0, 3), a(1, 3)]),
              mean([a(0, 4), a(1, 4), a(3, 4)]), mean([a(0, 5), a(1, 5), a(3, 5)])]
    np.testing.assert_allclose(got, expect, rtol=1e-6)


def test_blend_cross_fades_over_the_overlap():
    with AsyncPolicy(Recorder(), n_action_steps=2, lead=1, join="blend", overlap=2,
                     on_late="wait") as runner:
        got = run(runner, 5)
    a = lambda s, t: 100 * s + (t - s)  # noqa: E731
    # Chunk from step 1 takes over at 2: a = 1/3, 2/3, then chunk from 3 takes over at 4.
    expect = [a(0, 0), a(0, 1), 2 / 3 * a(0, 2) + 1 / 3 * a(1, 2),
              1 / 3 * a(0, 3) + 2 / 3 * a(1, 3), 2 / 3 * a(1, 4) + 1 / 3 * a(3, 4)]
    np.testing.assert_allclose(got, expect, rtol=1e-6)


def test_a_late_chunk_is_bridged_by_the_previous_one():
    # 0.3 s per chunk, 0.01 s per control step: the chunk asked at step 2 arrives ~30 steps
    # later; "continue" executes chunk 0 to its end (index 5) and then waits for it.
    policy = Recorder(delay_s=0.3)
    with AsyncPolicy(policy, n_action_steps=3, lead=1, on_late="continue") as runner:
        got = []
        for t in range(8):
            got.append(float(runner.select_action({"step": np.array([t])})))
            time.sleep(0.01)
    assert got[:6] == [0, 1, 2, 3, 4, 5]                 # chunk 0 bridges the late chunk
    assert got[6:] == [204, 205]                         # the chunk from step 2, index t - 2
    assert runner.stalls >= 2                              # chunk 0 itself, then the late one


def test_the_background_thread_overlaps_the_control_loop():
    # 5 control steps of 30 ms around one 100 ms chunk: the wait is less than the chunk.
    policy = Recorder(delay_s=0.1)
    with AsyncPolicy(policy, n_action_steps=3, lead=3, on_late="continue") as runner:
        runner.select_action({"step": np.array([0])})          # chunk 0: waits 0.1 s
        waited = runner.stall_s
        for t in range(1, 6):
            time.sleep(0.03)
            runner.select_action({"step": np.array([t])})
        assert runner.stall_s - waited < 0.05


def test_a_failing_producer_surfaces_in_the_caller_and_reset_recovers():
    with AsyncPolicy(Recorder(fail_at=2, delay_s=0.05), n_action_steps=3, lead=1, on_late="wait") as runner:
        run(runner, 3)
        with pytest.raises(AsyncPolicyError, match="control step 2.*simulated sensor decoder"):
            runner.select_action({"step": np.array([3])})
        with pytest.raises(AsyncPolicyError, match="reset"):
            runner.select_action({"step": np.array([4])})
        runner.reset()
        assert run(runner, 2) == [0, 1]


def test_close_and_reset_leave_no_thread_running():
    before = len(mode_threads())
    runner = AsyncPolicy(Recorder(delay_s=0.05), n_action_steps=2, lead=1)
    run(runner, 2)                                       # a chunk is in flight after step 1
    runner.reset()
    assert runner._pending is None and run(runner, 1) == [0]
    runner.close()
    runner.close()                                       # idempotent
    assert len(mode_threads()) == before
    with pytest.raises(RuntimeError, match="closed"):
        runner.select_action({"step": np.array([0])})


def test_bad_settings_and_non_finite_observations_are_refused():
    policy = Recorder()
    with pytest.raises(ValueError, match="lead"):
        AsyncPolicy(policy, lead=T)
    with pytest.raises(ValueError, match="n_action_steps"):
        AsyncPolicy(policy, n_action_steps=5, lead=2)
    with pytest.raises(ValueError, match="overlap"):
        AsyncPolicy(policy, n_action_steps=3, lead=1, join="blend", overlap=3)
    with pytest.raises(ValueError, match="join"):
        AsyncPolicy(policy, join="average")
    with pytest.raises(ValueError, match="not a policy"):
        AsyncPolicy(object())
    with AsyncPolicy(policy, n_action_steps=3, lead=1) as runner:
        with pytest.raises(ValueError, match=r"observation.state: contains NaN or inf at batch "
                                             r"index 1"):
            runner.select_action({"step": np.array([0]),
                                  "observation.state": np.array([[0.0, 1], [np.nan, 0]])})
        with pytest.raises(ValueError, match=r"observation.goal: contains NaN or inf$"):
            runner.select_action({"step": np.array([0]),
                                  "observation.goal": torch.tensor([0.0, math.inf])})
        assert policy.asked == []                        # refused before any work


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    path = make_file(tmp_path_factory.mktemp("data") / "demos.hdf5", n_per_task=4)
    return tiny_policy(mode.DemoDataset(path, ["state"], chunk=5)).eval()


@pytest.mark.parametrize("compiled", [False, True], ids=["policy", "compile_cached"])
def test_lead_zero_equals_the_synchronous_policy(policy, compiled):
    agent = mode.compile_cached(policy, precision="float32") if compiled else policy
    rng = np.random.default_rng(0)
    states = rng.normal(size=(12, 6))            # float64, unbatched: as a simulator gives them
    torch.manual_seed(0)
    agent.reset()
    sync = [agent.select_action({"observation.state": s, "task": TASKS[1]}) for s in states]
    torch.manual_seed(0)                          # the same noise, drawn on the worker thread
    with AsyncPolicy(agent, lead=0, on_late="wait") as runner:
        got = [runner.select_action({"observation.state": s, "task": TASKS[1]}) for s in states]
    assert runner.n_action_steps == policy.config.n_action_steps
    for a, b in zip(sync, got):
        assert a.shape == (3,) and torch.equal(a, b)


def test_a_policy_runner_uses_chunks_from_the_right_observations(policy):
    # lead 2: the action at step 5 (n = 3) is index 2 of the chunk computed at step 3.
    agent = mode.compile_cached(policy, precision="float32")
    states = np.random.default_rng(1).normal(size=(6, 6)).astype(np.float32)
    torch.manual_seed(3)
    with AsyncPolicy(agent, n_action_steps=3, lead=2, on_late="wait") as runner:
        got = [runner.select_action({"observation.state": s, "task": TASKS[0]}) for s in states]
    torch.manual_seed(3)
    first = agent.predict_action_chunk({"observation.state": states[0], "task": TASKS[0]})
    second = agent.predict_action_chunk({"observation.state": states[1], "task": TASKS[0]})
    for t in range(3):
        assert torch.equal(got[t], first[t])
        assert torch.equal(got[3 + t], second[2 + t])


class RtcRecorder(Recorder):
    """A Recorder that supports real-time chunking: it records the arguments and, like
    inpainting with the hard mask, starts its chunk with the first inference_delay actions left
    over."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.rtc_calls = []

    def supports_rtc(self):
        return True

    def predict_action_chunk(self, obs, noise=None, inference_delay=0, prev_chunk_left_over=None):
        chunk = super().predict_action_chunk(obs, noise)
        self.rtc_calls.append((int(obs["step"][0]), inference_delay,
                               None if prev_chunk_left_over is None
                               else prev_chunk_left_over[..., 0].tolist()))
        if prev_chunk_left_over is not None and inference_delay:
            chunk = chunk.clone()
            chunk[:inference_delay] = prev_chunk_left_over[:inference_delay]
        return chunk


def test_rtc_join_passes_the_remaining_actions_and_the_delay_by_hand():
    # n = 3, lead = 2, chunk 6: chunk k is asked at 3k - 2 (k >= 1) and takes over at 3k.
    policy = RtcRecorder()
    with AsyncPolicy(policy, n_action_steps=3, lead=2, join="rtc", on_late="wait") as runner:
        got = run(runner, 9)
    # Chunk 0 (asked at 0): 0..5. At step 1 the remaining actions of chunk 0 are 1..5 and the
    # delay is lead = 2, so chunk 1 (100..105 from step 1's observation) starts with the 1, 2
    # executed at steps 1, 2: [1, 2, 102, 103, 104, 105]; at step 4 its remainder is
    # [103, 104, 105], of which 103, 104 are executed at steps 4, 5 while chunk 2 is computed.
    assert policy.rtc_calls[0] == (0, 0, None)
    assert policy.rtc_calls[1] == (1, 2, [1.0, 2.0, 3.0, 4.0, 5.0])
    assert policy.rtc_calls[2] == (4, 2, [103.0, 104.0, 105.0])
    assert got == [0, 1, 2, 102, 103, 104, 402, 403, 404]
    # Each pinned prefix is what the robot executed during the computation.
    for start, delay, left in policy.rtc_calls[1:]:
        assert left[:delay] == got[start:start + delay]
    assert runner.rtc_delays == [2, 2, 2]          # "wait": no chunk arrives after its takeover


def test_rtc_join_measures_a_late_chunk_and_raises_the_delay():
    # Chunks that take ~3 control steps of 20 ms to arrive: the delay passed grows from lead = 1
    # to what was measured, capped at n_action_steps.
    policy = RtcRecorder(delay_s=0.07)
    with AsyncPolicy(policy, n_action_steps=3, lead=1, join="rtc") as runner:
        for t in range(12):
            runner.select_action({"step": np.array([t], np.float64)})
            time.sleep(0.02)
    assert runner.rtc_delays[0] == 1 and max(runner.rtc_delays) > 1
    assert all(1 <= d <= 3 for d in runner.rtc_delays)
    assert max(runner.arrival_steps) >= 2


def test_rtc_join_pins_no_more_than_a_trained_prefix():
    # A policy in the trained form knows prefixes of up to rtc_prefix_steps actions: a late
    # chunk's measured delay is capped there, and a lead beyond it is refused.
    policy = RtcRecorder(delay_s=0.07)
    policy.config.rtc_prefix_steps = 1
    with AsyncPolicy(policy, n_action_steps=3, lead=1, join="rtc") as runner:
        for t in range(12):
            runner.select_action({"step": np.array([t], np.float64)})
            time.sleep(0.02)
    assert max(runner.arrival_steps) >= 2 and runner.rtc_delays == [1] * len(runner.rtc_delays)
    with pytest.raises(ValueError, match="lead=2 exceeds the 1 prefix actions"):
        AsyncPolicy(policy, n_action_steps=3, lead=2, join="rtc")


def test_rtc_join_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="does not support real-time chunking"):
        AsyncPolicy(Recorder(), n_action_steps=3, lead=2, join="rtc")
    with pytest.raises(ValueError, match=r"lead <= n_action_steps <= chunk - lead"):
        AsyncPolicy(RtcRecorder(), n_action_steps=1, lead=2, join="rtc")
    with pytest.raises(ValueError, match=r"lead <= n_action_steps <= chunk - lead"):
        AsyncPolicy(RtcRecorder(), n_action_steps=2, lead=3, join="rtc")
    with pytest.raises(ValueError, match=r"lead \+ n_action_steps <= chunk"):   # n <= chunk - lead
        AsyncPolicy(RtcRecorder(), n_action_steps=3, lead=4, join="rtc")


def test_rtc_join_on_a_policy_continues_each_chunk(tmp_path):
    """A real policy (and its cached form): at every takeover the executed actions continue the
    previous chunk's, which the pinned prefix guarantees."""
    path = make_file(tmp_path / "demos.hdf5", n_per_task=2)
    ds = mode.DemoDataset(path, ["state"], chunk=5)
    policy = tiny_policy(ds).eval()
    obs = {"observation.state": torch.zeros(6), "task": TASKS[0]}
    for agent in (policy, mode.compile_cached(policy, precision="float32")):
        torch.manual_seed(0)
        with AsyncPolicy(agent, n_action_steps=2, lead=2, join="rtc", on_late="wait") as runner:
            for _ in range(8):
                runner.select_action(obs)
            assert runner.rtc_delays and set(runner.rtc_delays) == {2}
