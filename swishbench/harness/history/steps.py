"""Step changes in a series over commits (one machine, one scene, one column and step).

A series is each commit's records in commit order. The search is ruptures' PELT on the
per-commit medians of log(figure), with the L1 cost (a piecewise-constant median fit:
robust to the one process in several that runs a step ~9 % off, which an L2 fit takes for
a segment), and a penalty that grows with the series' own noise and length
(``PENALTY * noise * log(n)``; the noise is the median absolute difference of consecutive
commits, so a step does not raise it). Each change found is then sized: the ratio of the
medians after and before it, with a distribution-free interval (Hodges-Lehmann's, by
Mann-Whitney's inversion) from the records on either side up to the neighbouring changes;
a change whose interval includes no change, or whose size is under ``MIN_STEP``, is not
reported. ``benchmarks/history_steps.py`` measures how often a planted step is found at its
commit and how often a series without one reports any.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PENALTY = 3.0  # in units of noise * log(n) (benchmarks/history_steps.py: planted steps against A/A series)
MIN_STEP = 0.02  # smallest change reported (a ratio of 1.02 or 1/1.02)
LEVEL = 0.95


@dataclass
class Step:
    index: int  # position in the series of the first commit after the change
    commit: str
    ratio: float  # exp of the Hodges-Lehmann shift of log(figure): after / before
    lo: float
    hi: float
    before: int  # records behind each side
    after: int

    def as_dict(self) -> dict:
        return {"commit": self.commit, "index": self.index, "ratio": self.ratio, "ci": [self.lo, self.hi],
                "records_before": self.before, "records_after": self.after}


def noise(per_commit: np.ndarray) -> float:
    """The series' noise (log units): the median absolute difference between consecutive
    commits, scaled to a standard deviation of one commit's value (x 1.4826 / sqrt 2)."""
    d = np.abs(np.diff(per_commit))
    return float(1.4826 * np.median(d) / np.sqrt(2.0)) if len(d) else 0.0


def shift_interval(before: np.ndarray, after: np.ndarray, level: float = LEVEL) -> tuple[float, float, float]:
    """The Hodges-Lehmann shift (after - before, log units) and its distribution-free
    interval: the order statistics of the pairwise differences that Mann-Whitney's U
    quantile leaves out at ``level`` (normal approximation of U, rounded down: never narrower
    than the exact interval, at times one order statistic wider). Too few records a side
    for any interval at ``level`` (3 against 3, 2 against 10): (-inf, inf), so no step is
    claimed. The interval is computed on the records the change point was chosen from: it
    describes the step; the rate at which steps are found where there are none is what
    ``benchmarks/history_steps.py`` measures."""
    from statistics import (
        NormalDist,  # (not scipy's: `history show` answers in a fresh process within 1 s)
    )

    diffs = np.sort(np.subtract.outer(after, before).ravel())
    m, n = len(after), len(before)
    shift = float(np.median(diffs))
    z = NormalDist().inv_cdf(0.5 + level / 2)
    k = int(np.floor(m * n / 2 - z * np.sqrt(m * n * (m + n + 1) / 12.0)))
    if k < 1:
        return shift, float("-inf"), float("inf")
    return shift, float(diffs[k - 1]), float(diffs[len(diffs) - k])


NOISE_FLOOR = 1e-3  # log units: a series steadier than 0.1 % between commits (an accuracy figure) is not noiseless


def detect(commits: list[str], values: list[list[float]], penalty: float = PENALTY, min_step: float = MIN_STEP,
           level: float = LEVEL) -> list[Step]:
    """The steps in a series: ``values[i]`` are commit ``commits[i]``'s records' figures.
    A record that is not a positive finite number is left out (a commit with none is too)."""
    import ruptures

    logs = []
    for v in values:
        v = np.asarray(v, dtype=np.float64)
        v = v[np.isfinite(v) & (v > 0)]
        logs.append(np.log(v))
    keep = [i for i, v in enumerate(logs) if len(v)]
    if len(keep) < 4:
        return []
    logs = [logs[i] for i in keep]
    names = [commits[i] for i in keep]
    per_commit = np.array([np.median(v) for v in logs])
    n = len(per_commit)
    sigma = max(noise(per_commit), NOISE_FLOOR)
    algo = ruptures.Pelt(model="l1", min_size=2, jump=1).fit(per_commit.reshape(-1, 1))
    # The L1 cost of a segment is a sum of absolute deviations: scale its penalty by the noise.
    bounds = [b for b in algo.predict(pen=penalty * sigma * np.log(n)) if b < n]
    # Each change is sized on the records between its neighbours; a rejected change is dropped
    # and the others sized again over the wider windows it leaves, until all that remain hold.
    while True:
        edges = [0, *bounds, n]
        sized = []
        for j in range(1, len(edges) - 1):
            before = np.concatenate(logs[edges[j - 1]:edges[j]])
            after = np.concatenate(logs[edges[j]:edges[j + 1]])
            shift, lo, hi = shift_interval(before, after, level)
            held = (lo > 0 or hi < 0) and abs(shift) >= np.log1p(min_step)
            sized.append((edges[j], held, shift, lo, hi, len(before), len(after)))
        if all(h for _, h, *_ in sized):
            break
        bounds = [b for b, h, *_ in sized if h]
    return [Step(keep[b], names[b], float(np.exp(shift)), float(np.exp(lo)), float(np.exp(hi)), nb, na)
            for b, _, shift, lo, hi, nb, na in sized]
