"""ThreadGovernor: the thread count of the native kernels follows the calling thread's CPU share."""

import pytest
import torch

from mode.inference.threads import ThreadGovernor


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def feed(g: ThreadGovernor, share: float, windows: int) -> list[int]:
    """Run `windows` calls of one window each (20 ms wall, share * 20 ms CPU); the counts used."""
    used = []
    for _ in range(windows):
        n = g.threads()
        used.append(n)
        g.record(0.02, 0.02 * share, n)
    return used


def test_a_thread_that_runs_freely_keeps_the_full_count(two_threads):
    g = ThreadGovernor()
    assert feed(g, 0.97, 50) == [2] * 50
    assert g.switches == 0 and not g.serial


def test_a_starved_thread_drops_to_one_and_probes_with_backoff(two_threads):
    g = ThreadGovernor(probe_after=2, max_probe_after=8)
    # 1 starved window on 2 threads, 2 windows on 1, a failed probe on 2, then 4, 8, 8 on 1.
    assert feed(g, 0.5, 1 + 2 + 1 + 4 + 1 + 8 + 1 + 8) == (
        [2] + [1] * 2 + [2] + [1] * 4 + [2] + [1] * 8 + [2] + [1] * 8)
    assert g.switches == 4
    # The other process is gone: the next probe succeeds, the full count stays, the back-off
    # resets (a later starved window waits probe_after again).
    assert feed(g, 1.0, 1 + 5) == [2] * 6
    assert feed(g, 0.5, 1 + 2 + 1) == [2, 1, 1, 2]


def test_windows_accumulate_short_calls(two_threads):
    g = ThreadGovernor(window_s=0.02)
    for _ in range(3):                                   # 15 ms: no decision yet
        g.record(0.005, 0.001, 2)
    assert not g.serial and g.last_share is None
    g.record(0.005, 0.001, 2)                            # 20 ms at a 20% share
    assert g.serial and g.last_share == pytest.approx(0.2)


def test_a_pinned_count_and_a_single_thread_never_adapt(two_threads):
    pinned = ThreadGovernor(3)
    assert feed(pinned, 0.1, 5) == [3] * 5 and pinned.switches == 0
    torch.set_num_threads(1)
    g = ThreadGovernor()
    assert feed(g, 0.1, 5) == [1] * 5 and g.switches == 0


def test_measure_reads_both_clocks(two_threads):
    ticks = iter([0.0, 0.03])
    cpu = iter([1.0, 1.01])
    g = ThreadGovernor(wall_clock=lambda: next(ticks), cpu_clock=lambda: next(cpu))
    with g.measure() as n:
        assert n == 2
    assert g.serial and g.last_share == pytest.approx(1 / 3)


@pytest.mark.parametrize("kwargs, match", [
    (dict(threads=0), "positive int"), (dict(threads="many"), "positive int"),
    (dict(threads=True), "positive int"), (dict(min_share=0.0), "min_share"),
    (dict(window_s=0.0), "window_s"), (dict(probe_after=4, max_probe_after=2), "probe_after")])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ThreadGovernor(**kwargs)


def test_compile_cached_refuses_a_thread_count_for_the_torch_backend():
    import mode
    from conftest import tiny_config
    model = mode.MoDE(tiny_config()).eval()
    with pytest.raises(ValueError, match="native backend"):
        mode.compile_cached(model, backend="torch", threads=2)
    with pytest.raises(ValueError, match="positive int"):
        mode.compile_cached(model, threads=0, precision="float32")
    assert mode.compile_cached(model, backend="torch").governor is None
