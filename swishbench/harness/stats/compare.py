"""`swishbench compare` and the gate's statistics: one decision rule, sized honestly.

For every (column, step) of a comparison, an interval of the ratio new / base at a
confidence that is corrected for how many intervals are looked at (every gated step and
statistic, and every look of a sequential gate: Bonferroni, ``alpha / (tests x looks)``),
and one rule, with ``t`` the threshold, that both decides and stops:

- **slower** iff the interval lies wholly above ``1 + t``: a regression (exit 1);
- **faster** iff it lies wholly below ``1 / (1 + t)``; **unchanged** iff it lies within
  ``[1 / (1 + t), 1 + t]``; **not slower** iff it lies below ``1 + t`` and reaches below
  ``1 / (1 + t)``: each is judged and no regression;
- **undecided** iff it straddles ``1 + t`` (more samples could change the answer);
- **not judged**: too few samples, a step in one result only, one process a side where the
  spread between processes is unknown, or a GPU step under ``--normalize``.

Exit codes (the gate's too): 0 every step judged and no regression; 1 a regression beyond
the threshold (speed) or tolerance (accuracy) that no reviewed entry accepts; 3 could not
judge (some step undecided or not judged, or nothing to compare: the reason is named);
2 bad input. A CI job fails on 1 and 3.

Where the unit of the samples is: a gate's paired rounds come in blocks, each a fresh
pair of worker processes, and a process carries an offset for its life, so the interval is
a t-interval over the blocks' median log-ratios. Whole processes (several result files a
side, e.g. a gate's ``--keep``): a Welch t-interval over the processes' median
log-times. Two single result files hold one process each: the samples inside a process
are not independent of its offset (between processes of one commit the median moved by
3-7 % on a quiet machine and 28 % on a busy one), so without ``process_spread`` (the
spread a user measured and states) such a step is not judged; with it, the interval is
widened by that spread on both sides.

Accuracy is compared beside speed, per column, with its own tolerances (it is
deterministic for given artifacts and code, so no statistics). ``normalize`` divides by the
ratio of the two runs' calibration workload (a CPU figure) with its own interval carried
into each step's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swishbench.harness.records.reader import ResultSet, machines_differ

EXIT_OK, EXIT_REGRESSION, EXIT_BAD_INPUT, EXIT_CANNOT_JUDGE = 0, 1, 2, 3
MIN_SAMPLES = 5  # a side, for an interval of samples (or blocks) at all
MIN_PROCESSES = 3  # a side, for the whole-process interval
RESAMPLES = 2000
ACCURACY_TOLERANCES = {"vertex_rmse_mm": 0.05, "normal_mean_deg": 0.05, "reference_vertex_max_mm": 0.01,
                       "reference_normal_mean_deg": 0.01}
JUDGED = ("slower", "faster", "unchanged", "not slower")


@dataclass
class StepComparison:
    column: str
    step: str
    base_median_us: float
    new_median_us: float
    n_base: int
    n_new: int
    ratio: float
    ci: tuple[float, float] | None
    p_value: float | None
    verdict: str
    why: str = ""
    accepted: str = ""
    statistic: str = "median"  # what a sample is: a round's p25 or mean, a process's median, a raw sample
    confidence: float | None = None  # the interval's level, after the familywise correction

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass
class Comparison:
    steps: list[StepComparison] = field(default_factory=list)
    accuracy: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    cannot_judge: list[str] = field(default_factory=list)  # why the whole comparison could not be judged
    threshold: float = 0.10
    alpha: float = 0.05
    tests: int = 0  # intervals the familywise correction divides alpha by (steps x statistics x looks)
    normalized_by: float | None = None

    @property
    def regressions(self) -> list:
        speed = [s for s in self.steps if s.verdict == "slower" and not s.accepted]
        acc = [a for a in self.accuracy if a["verdict"] == "worse" and not a.get("accepted")]
        return speed + acc

    @property
    def unjudged(self) -> list[StepComparison]:
        return [s for s in self.steps if s.verdict not in JUDGED]

    @property
    def decided(self) -> bool:
        """Every step judged: more samples could not change the answer."""
        return bool(self.steps) and not self.unjudged and not self.cannot_judge

    def exit_code(self) -> int:
        if self.regressions:
            return EXIT_REGRESSION
        return EXIT_OK if self.decided else EXIT_CANNOT_JUDGE

    def why_not_judged(self) -> str:
        """One line: why this comparison could not be judged ('' where it was)."""
        if self.decided:
            return ""
        reasons = list(self.cannot_judge)
        if not self.steps and not reasons:
            reasons.append("no step to compare")
        if self.unjudged:
            names = ", ".join(f"{s.column} {s.step}" + (f" ({s.statistic})" if s.statistic else "")
                              for s in self.unjudged[:4])
            reasons.append(f"{len(self.unjudged)} step(s) {self.unjudged[0].verdict}: {names}"
                           + (" ..." if len(self.unjudged) > 4 else "") + f" ({self.unjudged[0].why})")
        return "; ".join(reasons)

    def as_dict(self) -> dict:
        return {"schema": "swishbench.compare/2", "threshold": self.threshold, "alpha": self.alpha,
                "tests": self.tests, "normalized_by": self.normalized_by, "warnings": self.warnings,
                "cannot_judge": self.cannot_judge, "steps": [s.as_dict() for s in self.steps],
                "accuracy": self.accuracy, "regressions": len(self.regressions), "exit_code": self.exit_code(),
                "why_not_judged": self.why_not_judged()}


def interval_verdict(ci: tuple[float, float] | None, threshold: float) -> tuple[str, str]:
    """(verdict, why) of one interval of new / base: the one rule of the module docstring."""
    if ci is None:
        return "not judged", "no interval"
    lo, hi = ci
    up, down = 1.0 + threshold, 1.0 / (1.0 + threshold)
    if lo > up:
        return "slower", f"interval [{lo:.3f}, {hi:.3f}] above {up:g}"
    if hi < down:
        return "faster", f"interval [{lo:.3f}, {hi:.3f}] below {down:.3f}"
    if hi < up:
        return ("unchanged" if lo >= down else "not slower"), f"interval [{lo:.3f}, {hi:.3f}] below {up:g}"
    return "undecided", f"interval [{lo:.3f}, {hi:.3f}] straddles {up:g}"


def familywise_level(alpha: float, tests: int) -> float:
    """The confidence of each of ``tests`` intervals that keeps the familywise error at ``alpha``."""
    return 1.0 - alpha / max(1, tests)


# ----------------------------------------------------------------------------- statistics
def ratio_ci(base, new, resamples: int = RESAMPLES, seed: int = 0, level: float = 0.95):
    """Ratio of medians new / base and its percentile-bootstrap interval (samples of one
    process a side: what it shows is that process's noise, not the spread between processes)."""
    base, new = np.asarray(base, dtype=np.float64), np.asarray(new, dtype=np.float64)
    ratio = float(np.median(new) / np.median(base))
    rng = np.random.default_rng(seed)
    b = np.median(base[rng.integers(0, len(base), (resamples, len(base)))], axis=1)
    n = np.median(new[rng.integers(0, len(new), (resamples, len(new)))], axis=1)
    lo, hi = np.percentile(n / b, [50 * (1 - level), 50 * (1 + level)])
    return ratio, (float(lo), float(hi))


def p_value(base, new) -> float:
    """Two-sided Mann-Whitney U (shown beside the interval; the verdict is the interval's)."""
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(np.asarray(new), np.asarray(base), alternative="two-sided").pvalue)


def block_interval(base, new, blocks=None, level: float = 0.95):
    """Paired rounds (base_i, new_i measured back to back) in ``blocks`` (a block id per
    pair; None: each pair its own): (ratio, interval, Wilcoxon p, blocks). A block's figure
    is the median of its pairs' log-ratios; the ratio and its t-interval are over blocks,
    since a block is a fresh pair of processes and a process carries an offset of its own."""
    from scipy.stats import ttest_1samp, wilcoxon

    r = np.log(np.asarray(new, dtype=np.float64)) - np.log(np.asarray(base, dtype=np.float64))
    blocks = np.arange(len(r)) if blocks is None else np.asarray(blocks)[:len(r)]
    medians = np.array([np.median(r[blocks == b]) for b in np.unique(blocks)])
    ratio = float(np.exp(np.mean(medians)))
    if len(medians) < 2 or not np.all(np.isfinite(medians)):
        return ratio, None, None, len(medians)
    if np.ptp(medians) == 0:  # every block alike: the interval is the point
        return ratio, (ratio, ratio), 1.0, len(medians)
    ci = ttest_1samp(medians, 0.0).confidence_interval(level)
    p = float(wilcoxon(medians).pvalue) if np.any(medians != 0) else 1.0
    return ratio, (float(np.exp(ci.low)), float(np.exp(ci.high))), p, len(medians)


def process_interval(base, new, level: float = 0.95):
    """Whole processes, one figure each (its median): (ratio of geometric means, Welch
    t-interval of the log-times' difference, Welch p)."""
    from scipy.stats import ttest_ind

    lb, ln = np.log(np.asarray(base, dtype=np.float64)), np.log(np.asarray(new, dtype=np.float64))
    ratio = float(np.exp(ln.mean() - lb.mean()))
    if np.ptp(lb) == 0 and np.ptp(ln) == 0:
        return ratio, (ratio, ratio), 1.0
    t = ttest_ind(ln, lb, equal_var=False)
    ci = t.confidence_interval(level)
    return ratio, (float(np.exp(ci.low)), float(np.exp(ci.high))), float(t.pvalue)


def compare_paired(base: dict, new: dict, threshold: float = 0.10, alpha: float = 0.05, accepted=None,
                   steps=None, columns=None, min_blocks: int = MIN_SAMPLES, blocks=None,
                   looks: int = 1) -> Comparison:
    """Per (column, step[, statistic]), rounds measured in pairs (the gate's workers):
    ``base``/``new`` map the key to the rounds' figures [us], index i of each measured back
    to back. The intervals are at the familywise level over every key compared and
    ``looks`` (the looks a sequential gate may take); a key in one side only is not judged."""
    out = Comparison(threshold=threshold, alpha=alpha)
    accepted = accepted or []
    wanted = [k for k in dict.fromkeys([*base, *new])
              if not (steps and k[1] not in steps) and not (columns and k[0] not in columns)]
    out.tests = len(wanted) * max(1, looks)
    level = familywise_level(alpha, out.tests)
    for key in wanted:
        column, step, statistic = (*key, "")[:3]
        if key not in base or key not in new:
            side = "base" if key in base else "head"
            out.steps.append(StepComparison(column, step, np.nan, np.nan, 0, 0, np.nan, None, None, "not judged",
                                            f"only the {side} measures it (renamed or dropped?)",
                                            statistic=statistic))
            continue
        b, n = np.asarray(base[key]), np.asarray(new[key])
        k = min(len(b), len(n))
        b, n = b[:k], n[:k]
        ratio, ci, p, nb = block_interval(b, n, blocks, level)
        v, why = interval_verdict(ci, threshold)
        if nb < min_blocks:
            v, why = "not judged", f"too few blocks ({nb}; at least {min_blocks})"
        out.steps.append(_with_acceptance(
            StepComparison(column, step, float(np.median(b)), float(np.median(n)), k, k, ratio, ci, p, v, why,
                           statistic=statistic, confidence=level), accepted))
    return out


def compare_accuracy(out: Comparison, base: dict, new: dict, accepted=None, columns=None,
                     tolerances: dict | None = None) -> None:
    """Add the accuracy rows (column -> figures) to ``out``."""
    tol = {**ACCURACY_TOLERANCES, **(tolerances or {})}
    for column, acc in base.items():
        if column not in new or (columns and column not in columns):
            continue
        for key, limit in tol.items():
            a, c = acc.get(key), new[column].get(key)
            if a is None or c is None:
                continue
            delta = c - a
            v = "worse" if delta > limit else ("better" if delta < -limit else "unchanged")
            row = {"column": column, "figure": key, "base": a, "new": c, "delta": delta, "tolerance": limit,
                   "verdict": v}
            if v == "worse":
                entry = next((e for e in accepted or [] if _accepts(e, column, key) and e.get("max_delta")
                              and delta <= e["max_delta"]), None)
                if entry:
                    row["accepted"] = f"{entry['what']}: {entry['why']} (up to +{entry['max_delta']:g})"
            out.accuracy.append(row)


# ----------------------------------------------------------------------------- accepted regressions
def load_accepted(path: Path | None) -> list[dict]:
    """Reviewed, committed entries that accept a named regression (TOML ``[[accepted]]``:
    backend, stage or accuracy figure, max_ratio or max_delta, what, why)."""
    if path is None or not Path(path).is_file():
        return []
    import tomllib

    from pydantic import BaseModel, ConfigDict, Field, ValidationError

    from swishbench.errors import ConfigError

    class Accepted(BaseModel):
        model_config = ConfigDict(extra="forbid")
        backend: str = Field("*", description="column name, or * for all")
        stage: str = Field("*", description="step, accuracy figure, or *")
        max_ratio: float | None = Field(None, gt=1.0, description="accept a speed ratio up to this")
        max_delta: float | None = Field(None, gt=0.0, description="accept an accuracy change up to this")
        what: str = Field(min_length=1)
        why: str = Field(min_length=1)

    try:
        entries = tomllib.loads(Path(path).read_text()).get("accepted", [])
        return [Accepted.model_validate(e).model_dump() for e in entries]
    except (tomllib.TOMLDecodeError, ValidationError) as e:
        raise ConfigError(f"{path}: {e}") from None


def _with_acceptance(row: "StepComparison", accepted: list[dict]) -> "StepComparison":
    """A significant slowdown that a reviewed entry accepts (within its ratio) is marked so."""
    if row.verdict == "slower":
        entry = next((e for e in accepted if _accepts(e, row.column, row.step) and e.get("max_ratio")
                      and row.ratio <= e["max_ratio"]), None)
        if entry:
            row.accepted = f"{entry['what']}: {entry['why']} (up to x{entry['max_ratio']:g})"
    return row


def _accepts(entry: dict, column: str, step: str) -> bool:
    return entry["backend"] in ("*", column) and entry["stage"] in ("*", step)


# ----------------------------------------------------------------------------- comparing
def compare(base: ResultSet | list[ResultSet], new: ResultSet | list[ResultSet], threshold: float = 0.10,
            alpha: float = 0.05, normalize: bool = False, accepted: list[dict] | None = None,
            steps: list[str] | None = None, columns: list[str] | None = None, tolerances: dict | None = None,
            process_spread: float | None = None) -> Comparison:
    """Two results of one scene, step by step. Each side is one result file (one process)
    or a list of them (one process a file: the unit of the interval is then the process)."""
    bases = base if isinstance(base, list) else [base]
    news = new if isinstance(new, list) else [new]
    first_b, first_n = bases[0], news[0]
    out = Comparison(threshold=threshold, alpha=alpha)
    accepted = accepted or []
    differ = machines_differ(first_b.machine, first_n.machine)
    if differ:
        out.warnings.append("the machines differ: " + ", ".join(f"{k} {a} (base) / {b} (new)"
                                                                for k, (a, b) in differ.items())
                            + ("" if normalize else "; ratios are not normalised (use --normalize)"))
    factor = _normalization(bases, news, out) if normalize else None
    changed = [a for a in first_b.artifacts if a in first_n.artifacts and first_b.artifacts[a] != first_n.artifacts[a]
               and None not in first_b.artifacts[a] + first_n.artifacts[a]]
    if changed:
        out.warnings.append(f"the artifacts differ (bake or model sha256 of {', '.join(changed)}): the accuracy "
                            "changes include a different bake or model, not only the runtime")
    if not all(r.raw for r in bases + news):
        out.warnings.append("a result keeps medians only (swishbench.run/1 or pytest-benchmark without data): "
                            "its steps are not judged")
    keys = [k for k in dict.fromkeys([*first_b.keys(), *first_n.keys()])
            if not (steps and k[1] not in steps) and not (columns and k[0] not in columns)]
    if not keys:
        out.cannot_judge.append("no (column, step) to compare (another scene, or --stages names none)")
    out.tests = len(keys)
    level = familywise_level(alpha, out.tests)
    by_process = len(bases) >= 2 and len(news) >= 2
    for key in keys:
        row = _compare_step(key, bases, news, threshold, level, by_process, factor, process_spread)
        if normalize and factor is None and row.verdict != "not judged":
            row.verdict, row.why = "not judged", "--normalize asked for, and the calibration cannot normalise it"
        out.steps.append(_with_acceptance(row, accepted))
    compare_accuracy(out, first_b.accuracy, first_n.accuracy, accepted, columns, tolerances)
    return out


def _compare_step(key, bases, news, threshold, level, by_process, factor, process_spread) -> StepComparison:
    column, step = key
    if any(key not in r.samples for r in bases + news):
        side = "base" if all(key in r.samples for r in bases) else "new"
        return StepComparison(column, step, np.nan, np.nan, 0, 0, np.nan, None, None, "not judged",
                              f"only the {side} result measures it (renamed or dropped?)")
    device = bases[0].devices.get(key, "cpu")
    if by_process:
        b = np.array([np.median(r.samples[key]) for r in bases])
        n = np.array([np.median(r.samples[key]) for r in news])
    else:
        b, n = np.asarray(bases[0].samples[key], float), np.asarray(news[0].samples[key], float)
    if factor is not None and device == "cpu":
        n = n / factor[0]
    row = StepComparison(column, step, float(np.median(b)), float(np.median(n)), len(b), len(n), float("nan"),
                         None, None, "not judged", statistic="process medians" if by_process else "samples",
                         confidence=level)
    if by_process:
        if min(len(b), len(n)) < MIN_PROCESSES:
            row.ratio = float(np.median(n) / np.median(b))
            row.why = f"too few processes ({len(b)} base, {len(n)} new; at least {MIN_PROCESSES} a side)"
            return row
        row.ratio, row.ci, row.p_value = process_interval(b, n, level)
    else:
        if min(len(b), len(n)) < MIN_SAMPLES:
            row.ratio = float(np.median(n) / np.median(b))
            row.why = f"too few samples ({len(b)} base, {len(n)} new; at least {MIN_SAMPLES} a side)"
            return row
        row.ratio, row.ci = ratio_ci(b, n, level=level)
        row.p_value = p_value(b, n)
    if factor is not None and device == "cpu":  # the calibration ratio's own interval, carried
        lo_f, hi_f = factor[1]
        row.ci = (row.ci[0] * factor[0] / hi_f, row.ci[1] * factor[0] / lo_f)
    if factor is not None and device != "cpu":
        row.why = f"on {device}: a CPU calibration workload does not normalise a GPU step (compare without --normalize)"
        return row
    if not by_process:
        if process_spread is None:
            v, why = interval_verdict(row.ci, threshold)
            row.why = (f"one process a side: its samples do not show the spread between processes ({why}); "
                       "compare several runs a side, use `swishbench gate`, or state --process-spread")
            return row
        row.ci = (row.ci[0] / (1 + process_spread), row.ci[1] * (1 + process_spread))
    row.verdict, row.why = interval_verdict(row.ci, threshold)
    return row


def _normalization(bases: list[ResultSet], news: list[ResultSet], out: Comparison):
    """(new / base calibration ratio, its interval), or None (the reason in ``out``)."""
    b = [v for r in bases for v in r.calibration_samples_us]
    n = [v for r in news for v in r.calibration_samples_us]
    if min(len(b), len(n)) < MIN_SAMPLES:
        out.cannot_judge.append("--normalize: a result records no calibration samples (only a median, or none): "
                                "the normalisation's own uncertainty is unknown")
        return None
    ratio, ci = ratio_ci(b, n)
    out.normalized_by = ratio
    return ratio, ci
