"""The compiled policy under concurrent callers, and thread-count settings.

The native blocks keep no mutable state between calls (scratch is per call, packed weights are
read-only), so predict_action_chunk may run from several threads at once; select_action is not
shared across threads (its action queue belongs to one control loop: use one CachedPolicy per
thread, which shares nothing but is cheap to build)."""

from __future__ import annotations

import threading

import torch

import mode
from mode.inference.threads import ThreadGovernor
from policy_fixtures import make_file, tiny_policy


def test_compiled_policy_from_several_threads_gives_the_serial_results(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    policy = tiny_policy(ds).eval()
    fast = mode.compile_cached(policy, precision="float32")
    g = torch.Generator().manual_seed(0)
    tasks = sorted(set(ds.instructions.values()))
    cases = [({"observation.state": torch.randn(3, 6, generator=g), "task": [tasks[i % 3]] * 3},
              torch.randn(3, 5, 3, generator=g)) for i in range(8)]
    serial = [fast.predict_action_chunk(obs, noise=n) for obs, n in cases]
    results: dict[tuple[int, int], torch.Tensor] = {}
    errors: list[BaseException] = []

    def worker(t: int) -> None:
        try:
            for r in range(5):
                for i, (obs, n) in enumerate(cases):
                    results[t, r, i] = fast.predict_action_chunk(obs, noise=n)
        except BaseException as err:                 # surfaced below, not lost in a thread
            errors.append(err)

    threads = [threading.Thread(target=worker, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    assert len(results) == 4 * 5 * len(cases)
    for (t, r, i), out in results.items():
        torch.testing.assert_close(out, serial[i], rtol=0, atol=1e-6)


class FakeClocks:
    """Wall and thread-CPU clocks that advance together per reading: the calling thread gets
    `share` of the wall time (1.0: it runs freely; 0.5: it shares its core)."""

    def __init__(self, share: float, tick: float = 0.01):
        self.share, self.tick, self.t = share, tick, 0.0

    def wall(self) -> float:
        self.t += self.tick
        return self.t

    def cpu(self) -> float:
        return self.t * self.share


def spy_threads(fast) -> list[int]:
    """Record the thread count every native call of a CachedPolicy receives."""
    seen: list[int] = []

    class Spy:
        def __init__(self, impl):
            self.impl = impl

        def forward(self, *args):                     # ..., threads
            seen.append(args[-1])
            return self.impl.forward(*args)

        def __getattr__(self, name):
            return getattr(self.impl, name)

    step = fast.fast.denoiser.step_kernel          # one native call per denoising step
    step._impl = Spy(step._impl)
    return seen


def test_kernels_use_torch_thread_count_and_leave_it_unchanged(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    policy = tiny_policy(ds).eval()
    obs = {"observation.state": torch.randn(1, 6), "task": [sorted(ds.instructions.values())[0]]}
    before = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)             # sets the shared libgomp's count too
            omp_before = mode.build_info()["omp_max_threads"]
            fast = mode.compile_cached(policy, precision="float32")
            clocks = FakeClocks(share=1.0)
            fast.fast.governor = ThreadGovernor(wall_clock=clocks.wall, cpu_clock=clocks.cpu)
            seen = spy_threads(fast)
            fast.predict_action_chunk(obs)
            assert seen and set(seen) == {n}
            assert torch.get_num_threads() == n
            pinned = mode.compile_cached(policy, threads=3, precision="float32")
            seen = spy_threads(pinned)
            pinned.predict_action_chunk(obs)
            assert set(seen) == {3} and torch.get_num_threads() == n
            assert mode.build_info()["omp_max_threads"] == omp_before
    finally:
        torch.set_num_threads(before)


def test_a_starved_caller_drops_to_one_thread_and_gets_the_same_actions(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    policy = tiny_policy(ds).eval()
    obs = {"observation.state": torch.randn(2, 6), "task": [sorted(ds.instructions.values())[0]] * 2}
    noise = torch.randn(2, 5, 3)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        free = mode.compile_cached(policy, threads=2, precision="float32").predict_action_chunk(obs, noise=noise)
        fast = mode.compile_cached(policy, precision="float32")
        clocks = FakeClocks(share=0.5)                 # every 10 ms step runs 5 ms: starved
        fast.fast.governor = ThreadGovernor(wall_clock=clocks.wall, cpu_clock=clocks.cpu,
                                            window_s=0.005, probe_after=64)
        seen = spy_threads(fast)
        got = fast.predict_action_chunk(obs, noise=noise)
        # The first step ran on 2; after its window, 1.
        assert seen[0] == 2 and set(seen[1:]) == {1}
        assert fast.fast.governor.switches == 1 and torch.get_num_threads() == 2
        assert torch.equal(got, free)                # the count never changes the result
    finally:
        torch.set_num_threads(before)
