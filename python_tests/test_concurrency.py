"""The compiled policy under concurrent callers, and thread-count settings.

The native blocks keep no mutable state between calls (scratch is per call, packed weights are
read-only), so predict_action_chunk may run from several threads at once; select_action is not
shared across threads (its action queue belongs to one control loop: use one CachedPolicy per
thread, which shares nothing but is cheap to build)."""

from __future__ import annotations

import threading

import torch

import mode
from policy_fixtures import make_file, tiny_policy


def test_compiled_policy_from_several_threads_gives_the_serial_results(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    policy = tiny_policy(ds).eval()
    fast = mode.compile_cached(policy)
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


def test_kernels_use_torch_thread_count_and_leave_it_unchanged(tmp_path):
    ds = mode.DemoDataset(make_file(tmp_path / "d.hdf5", n_per_task=2), ["state"], chunk=5)
    fast = mode.compile_cached(tiny_policy(ds).eval())
    blocks = fast.fast.denoiser.native
    seen: list[int] = []

    class Spy:
        def __init__(self, impl):
            self.impl = impl

        def forward(self, *args):                     # (h, batch, tokens, step, threads)
            seen.append(args[-1])
            return self.impl.forward(*args)

        def __getattr__(self, name):
            return getattr(self.impl, name)

    for b in blocks:
        b._impl = Spy(b._impl)
    obs = {"observation.state": torch.randn(1, 6), "task": [sorted(ds.instructions.values())[0]]}
    before = torch.get_num_threads()
    omp_before = mode.build_info()["omp_max_threads"]
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            seen.clear()
            fast.predict_action_chunk(obs)
            assert seen and set(seen) == {n}
            assert torch.get_num_threads() == n
        assert mode.build_info()["omp_max_threads"] == omp_before
    finally:
        torch.set_num_threads(before)
