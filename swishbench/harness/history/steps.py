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
    ratio: float  # median after / median before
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
    quantile leaves out at ``level`` (normal approximation of U, with its continuity)."""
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


def detect(commits: list[str], values: list[list[float]], penalty: float = PENALTY, min_step: float = MIN_STEP,
           level: float = LEVEL) -> list[Step]:
    """The steps in a series: ``values[i]`` are commit ``commits[i]``'s records' figures (> 0)."""
    import ruptures

    logs = [np.log(np.asarray(v, dtype=np.float64)) for v in values]
    keep = [i for i, v in enumerate(logs) if len(v) and np.all(np.isfinite(v))]
    if len(keep) < 4:
        return []
    logs = [logs[i] for i in keep]
    names = [commits[i] for i in keep]
    per_commit = np.array([np.median(v) for v in logs])
    n = len(per_commit)
    sigma = noise(per_commit)
    if sigma == 0.0:
        sigma = 1e-9
    algo = ruptures.Pelt(model="l1", min_size=2, jump=1).fit(per_commit.reshape(-1, 1))
    # The L1 cost of a segment is a sum of absolute deviations: scale its penalty by the noise.
    bounds = [0] + [b for b in algo.predict(pen=penalty * sigma * np.log(n)) if b < n] + [n]
    steps = []
    for j in range(1, len(bounds) - 1):
        before = np.concatenate(logs[bounds[j - 1]:bounds[j]])
        after = np.concatenate(logs[bounds[j]:bounds[j + 1]])
        shift, lo, hi = shift_interval(before, after, level)
        if (lo > 0 or hi < 0) and abs(shift) >= np.log1p(min_step):
            steps.append(Step(keep[bounds[j]], names[bounds[j]], float(np.exp(shift)), float(np.exp(lo)),
                              float(np.exp(hi)), len(before), len(after)))
    return steps
