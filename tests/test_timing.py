"""The timing loop with an injected fake clock: warm-up excluded, calibration, statistics."""

import numpy as np
import pytest

from swishbench.harness.timing import NullTimer, calibrate, summarize, time_step, warm_up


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
    samples = time_step(step, NullTimer(clock), 10, thread_clock=thread)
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

    samples = time_step(lambda: clock.advance(2e-6), NullTimer(clock), 4, before=before, thread_clock=clock)
    assert seen == [0, 1, 2, 3]
    assert samples.device_s == pytest.approx([2e-6] * 4)


@pytest.mark.parametrize("estimate, expect", [(1e-3, 50), (1e-6, 200), (1.0, 5), (0.0, 200), (float("nan"), 200)])
def test_calibration_fills_the_time_budget_within_bounds(estimate, expect):
    assert calibrate(estimate, min_time_s=0.05, min_reps=5, max_reps=200) == expect


def test_summarize_refuses_empty_samples():
    with pytest.raises(ValueError, match="no samples"):
        summarize([])
