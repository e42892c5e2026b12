"""The timing loop with an injected fake clock: warm-up excluded, calibration, statistics."""

import numpy as np
import pytest

from swishbench.backends.base import Timer
from swishbench.harness.measure.timing import calibrate, summarize, time_step, warm_up


class FakeClock:
    """A clock that each step advances by the next scripted duration."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def advance(self, seconds):
        self.now += seconds


def test_warm_up_calls_never_reach_the_samples():
    clock, thread = FakeClock(), FakeClock()
    durations = iter([5.0, 5.0, 5.0] + [1e-3 * k for k in range(1, 11)])  # 3 slow warm-up calls (compile)

    def step():
        d = next(durations)
        clock.advance(d)
        thread.advance(d / 2)

    warm = warm_up(step, lambda: None, 3, clock=clock)
    samples = time_step(step, Timer(clock=clock), 10, thread_clock=thread)
    assert warm == pytest.approx(15.0)
    assert samples.device_s == pytest.approx([1e-3 * k for k in range(1, 11)])
    assert samples.thread_s == pytest.approx([0.5e-3 * k for k in range(1, 11)])
    stats = summarize(samples.device_s)
    assert stats["reps"] == 10
    assert stats["median_us"] == pytest.approx(5500.0)  # median of 1..10 ms
    assert stats["iqr_us"] == pytest.approx(np.percentile(np.arange(1, 11), 75) * 1e3 - np.percentile(np.arange(1, 11), 25) * 1e3)
    assert stats["p95_us"] == pytest.approx(9550.0)


def test_inputs_change_between_samples_outside_the_timed_region():
    clock = FakeClock()
    seen = []

    def before(r):
        clock.advance(100.0)  # setting poses is not timed
        seen.append(r)

    samples = time_step(lambda: clock.advance(2e-6), Timer(clock=clock), 4, before=before, thread_clock=clock)
    assert seen == [0, 1, 2, 3]
    assert samples.device_s == pytest.approx([2e-6] * 4)


def test_the_timer_synchronises_at_both_marks_and_reads_its_clock():
    """backends.base.Timer: the device is synchronised before each mark is read, on the
    injected clock; without a synchronise it times the clock alone."""
    clock, synced = FakeClock(), []
    timer = Timer(lambda: synced.append(clock()), clock=clock)
    clock.advance(1.0)
    timer.start()
    clock.advance(3e-3)
    assert timer.stop() == pytest.approx(3e-3)
    assert synced == pytest.approx([1.0, 1.003])
    bare = Timer(clock=clock)
    bare.start()
    clock.advance(5e-3)
    assert bare.stop() == pytest.approx(5e-3)


@pytest.mark.parametrize("estimate, expect", [(1e-3, 50), (1e-6, 200), (1.0, 5), (0.0, 200), (float("nan"), 200)])
def test_calibration_fills_the_time_budget_within_bounds(estimate, expect):
    assert calibrate(estimate, min_time_s=0.05, min_reps=5, max_reps=200) == expect


def test_summarize_refuses_empty_samples():
    with pytest.raises(ValueError, match="no samples"):
        summarize([])


class FakeDevice:
    """A device with a queue: ``run`` costs the host ``issue`` seconds of thread time and the
    device ``work`` seconds; ``elapsed()`` waits (spinning: the host's thread clock runs on
    during the wait, as CUDA's event synchronise does)."""

    kind, min_sample_s = "events", 1e-4

    def __init__(self, issue, work):
        self.wall, self.thread, self.process = FakeClock(), FakeClock(), FakeClock()
        self.issue, self.work, self.queued, self.holds, self.flushes = issue, work, 0.0, [], 0

    def run(self):
        self.thread.advance(self.issue)
        self.process.advance(self.issue)
        self.queued += self.work

    def start(self):
        self.queued = 0.0

    def end(self):
        pass

    def elapsed(self):
        self.thread.advance(self.queued)  # the spin-wait
        return self.queued

    def hold(self, s):
        self.holds.append(s)

    def flush(self):
        self.flushes += 1


def test_thread_time_is_the_issue_cost_never_the_wait():
    dev = FakeDevice(issue=3e-6, work=50e-6)
    got = time_step(dev.run, dev, 4, inner=8, hold_s=1e-4, thread_clock=dev.thread, process_clock=dev.process)
    assert got.device_s == pytest.approx([50e-6] * 4)  # per call: the batch divided by inner
    assert got.thread_s == pytest.approx([3e-6] * 4)  # issue only: the wait is not in it
    assert got.process_s == pytest.approx([3e-6] * 4)
    assert dev.holds == [1e-4] * 4  # the queue is filled before every sample


def test_inner_calls_amortise_the_timer_and_hold_outlasts_the_issue():
    from swishbench.harness.measure.timing import HOLD_MARGIN_S, hold_seconds, inner_calls

    assert inner_calls(10e-6, 2e-4) == 20
    assert inner_calls(1e-3, 2e-4) == 1
    assert inner_calls(1e-6, 0.0) == 1  # CPU wall timers need no batching
    assert hold_seconds(5e-6, 20) == pytest.approx(1.5 * 5e-6 * 20 + HOLD_MARGIN_S)


def test_cold_samples_flush_before_every_call_and_go_apart():
    dev = FakeDevice(issue=1e-6, work=20e-6)
    got = time_step(dev.run, dev, 5, inner=7, cold=True, thread_clock=dev.thread, process_clock=dev.process)
    assert dev.flushes == 5 and got.cold_s == pytest.approx([20e-6] * 5)
    assert got.device_s == [] and got.thread_s == []


def test_latency_is_host_wall_from_idle_to_the_synchronised_end():
    from swishbench.harness.measure.timing import latency_step

    clock, synced = FakeClock(), []
    got = latency_step(lambda: clock.advance(7e-6), lambda: synced.append(clock()), 3, clock=clock)
    assert got.latency_s == pytest.approx([7e-6] * 3) and len(synced) == 6
