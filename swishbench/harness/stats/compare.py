"""`swishbench compare`: two results, step by step, with a verdict that holds on a noisy machine.

For every (backend column, step) both results have, the **ratio of medians** new / base
with a 95 % **bootstrap** confidence interval (each side resampled with replacement,
2000 times), and the two-sided **Mann-Whitney U** p-value. Verdicts, with ``t`` the
threshold (default 10 %) and ``alpha`` the significance (default 0.01):

- **slower**: significant (p < alpha and the interval above 1) and the ratio > 1 + t;
- **faster**: significant (interval below 1) and the ratio < 1 / (1 + t);
- **unchanged**: the interval inside [1 / (1 + t), 1 + t], or a significant change
  smaller than the threshold;
- **inconclusive**: anything else (an interval too wide to say), and any step with fewer
  than MIN_SAMPLES samples a side (e.g. ``swishbench.run/1`` files, which kept medians).

Accuracy is compared beside speed, per column, with its own tolerances (it is
deterministic for given artifacts and code, so no statistics): vertex RMSE, normal-map
mean angle and the deviation from the float64 reference. A regression beyond the
threshold (speed) or the tolerance (accuracy) fails (exit 1) unless a reviewed entry of
``bench_configs/accepted_regressions.toml`` accepts it; the report shows it as accepted.
Results from different machines are flagged, and with ``normalize`` the ratios are
divided by the ratio of the two runs' calibration workload (the machine's own speed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swishbench.harness.records.reader import ResultSet, machines_differ

MIN_SAMPLES = 5
RESAMPLES = 2000
ACCURACY_TOLERANCES = {"vertex_rmse_mm": 0.05, "normal_mean_deg": 0.05, "reference_vertex_max_mm": 0.01,
                       "reference_normal_mean_deg": 0.01}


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

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass
class Comparison:
    steps: list[StepComparison] = field(default_factory=list)
    accuracy: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    threshold: float = 0.10
    alpha: float = 0.01
    normalized_by: float | None = None

    @property
    def regressions(self) -> list:
        speed = [s for s in self.steps if s.verdict == "slower" and not s.accepted]
        acc = [a for a in self.accuracy if a["verdict"] == "worse" and not a.get("accepted")]
        return speed + acc

    def exit_code(self) -> int:
        return 1 if self.regressions else 0

    def as_dict(self) -> dict:
        return {"schema": "swishbench.compare/1", "threshold": self.threshold, "alpha": self.alpha,
                "normalized_by": self.normalized_by, "warnings": self.warnings,
                "steps": [s.as_dict() for s in self.steps], "accuracy": self.accuracy,
                "regressions": len(self.regressions)}


# ----------------------------------------------------------------------------- statistics
def ratio_ci(base, new, resamples: int = RESAMPLES, seed: int = 0, level: float = 0.95):
    """Ratio of medians new / base and its percentile-bootstrap interval."""
    base, new = np.asarray(base, dtype=np.float64), np.asarray(new, dtype=np.float64)
    ratio = float(np.median(new) / np.median(base))
    rng = np.random.default_rng(seed)
    b = np.median(base[rng.integers(0, len(base), (resamples, len(base)))], axis=1)
    n = np.median(new[rng.integers(0, len(new), (resamples, len(new)))], axis=1)
    lo, hi = np.percentile(n / b, [50 * (1 - level), 50 * (1 + level)])
    return ratio, (float(lo), float(hi))


def p_value(base, new) -> float:
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(np.asarray(new), np.asarray(base), alternative="two-sided").pvalue)


def verdict(ratio: float, ci, p: float | None, threshold: float, alpha: float, n_base: int, n_new: int):
    """(verdict, why) of one step; see the module docstring."""
    if min(n_base, n_new) < MIN_SAMPLES:
        return "inconclusive", f"too few samples ({n_base} base, {n_new} new; at least {MIN_SAMPLES} a side)"
    lo, hi = ci
    up, down = 1.0 + threshold, 1.0 / (1.0 + threshold)
    significant = p is not None and p < alpha
    if significant and lo > 1.0 and ratio > up:
        return "slower", f"{100 * (ratio - 1):.1f}% slower, p = {p:.2g}"
    if significant and hi < 1.0 and ratio < down:
        return "faster", f"{100 * (1 - ratio):.1f}% faster, p = {p:.2g}"
    if down <= lo and hi <= up:
        return "unchanged", "interval within the threshold"
    if significant and down <= ratio <= up:
        return "unchanged", f"a significant change smaller than the threshold ({100 * (ratio - 1):+.1f}%)"
    return "inconclusive", f"interval [{lo:.3f}, {hi:.3f}] too wide for a {100 * threshold:g}% threshold"


def paired_ratio(base, new, resamples: int = 1000, seed: int = 0, level: float = 0.95, blocks=None):
    """Paired rounds (base_i, new_i measured back to back): the ratio exp(HL) of the
    Hodges-Lehmann estimate of the log-ratios (the median of their pairwise means), its
    bootstrap interval over pairs, and the Wilcoxon signed-rank p-value.

    ``blocks`` (a block id per pair): pairs measured by one pair of worker processes. A
    process carries an offset of its own for its whole life (on the dev VM numpy's deform
    differed 1.5x between two processes of the same code), which pairs within it cannot
    average out; so the unit is then the block: the interval resamples blocks, and the
    p-value is Wilcoxon's over the blocks' median log-ratios."""
    from scipy.stats import wilcoxon

    r = np.log(np.asarray(new, dtype=np.float64)) - np.log(np.asarray(base, dtype=np.float64))
    if blocks is not None:
        return _block_ratio(r, np.asarray(blocks), resamples, seed, level)
    i, j = np.triu_indices(len(r))
    hl = float(np.median(0.5 * (r[i] + r[j])))
    rng = np.random.default_rng(seed)
    boot = r[rng.integers(0, len(r), (resamples, len(r)))]  # (resamples, pairs), vectorised
    walsh = 0.5 * (boot[:, i] + boot[:, j])
    lo, hi = np.percentile(np.median(walsh, axis=1), [50 * (1 - level), 50 * (1 + level)])
    p = float(wilcoxon(r).pvalue) if np.any(r != 0) else 1.0
    return float(np.exp(hl)), (float(np.exp(lo)), float(np.exp(hi))), p


def _block_ratio(r: np.ndarray, blocks: np.ndarray, resamples: int, seed: int, level: float):
    from scipy.stats import wilcoxon

    ids = np.unique(blocks)
    per_block = [r[blocks == b] for b in ids]
    medians = np.array([np.median(x) for x in per_block])
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(ids), (resamples, len(ids)))
    sizes = {len(x) for x in per_block}
    if len(sizes) == 1:  # the gate's blocks are all one size: vectorised
        boot = np.median(np.stack(per_block)[picks].reshape(resamples, -1), axis=1)
    else:
        boot = np.array([np.median(np.concatenate([per_block[k] for k in row])) for row in picks])
    lo, hi = np.percentile(boot, [50 * (1 - level), 50 * (1 + level)])
    p = float(wilcoxon(medians).pvalue) if len(ids) > 1 and np.any(medians != 0) else 1.0
    return float(np.exp(np.median(r))), (float(np.exp(lo)), float(np.exp(hi))), p


def compare_paired(base: dict, new: dict, threshold: float = 0.10, alpha: float = 0.01, accepted=None,
                   steps=None, columns=None, min_pairs: int = MIN_SAMPLES, blocks=None) -> Comparison:
    """Per step, rounds measured in pairs (the gate's workers): ``base``/``new`` map
    (column, step) -> the rounds' medians [us], index i of each measured back to back."""
    out = Comparison(threshold=threshold, alpha=alpha)
    accepted = accepted or []
    for key in base:
        column, step = key
        if key not in new or (steps and step not in steps) or (columns and column not in columns):
            continue
        b, n = np.asarray(base[key]), np.asarray(new[key])
        k = min(len(b), len(n))
        b, n = b[:k], n[:k]
        if k >= 2:
            ratio, ci, p = paired_ratio(b, n, blocks=None if blocks is None else blocks[:k])
        else:
            ratio, ci, p = float(np.median(n) / np.median(b)), None, None
        v, why = verdict(ratio, ci, p, threshold, alpha, k if k >= min_pairs else 0, k)
        if k < min_pairs:
            why = f"too few pairs of rounds ({k}; at least {min_pairs})"
        out.steps.append(_with_acceptance(
            StepComparison(column, step, float(np.median(b)), float(np.median(n)), k, k, ratio, ci, p, v, why),
            accepted))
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
def compare(base: ResultSet, new: ResultSet, threshold: float = 0.10, alpha: float = 0.01,
            normalize: bool = False, accepted: list[dict] | None = None, steps: list[str] | None = None,
            columns: list[str] | None = None, tolerances: dict | None = None) -> Comparison:
    out = Comparison(threshold=threshold, alpha=alpha)
    accepted = accepted or []
    differ = machines_differ(base.machine, new.machine)
    if differ:
        out.warnings.append("the machines differ: " + ", ".join(f"{k} {a} (base) / {b} (new)"
                                                                for k, (a, b) in differ.items())
                            + ("" if normalize else "; ratios are not normalised (use --normalize)"))
    factor = 1.0
    if normalize:
        if base.calibration_us and new.calibration_us:
            factor = new.calibration_us / base.calibration_us
            out.normalized_by = factor
        else:
            out.warnings.append("--normalize: a result has no calibration workload; ratios are not normalised")
    changed = [a for a in base.artifacts if a in new.artifacts and base.artifacts[a] != new.artifacts[a]
               and None not in base.artifacts[a] + new.artifacts[a]]
    if changed:
        out.warnings.append(f"the artifacts differ (bake or model sha256 of {', '.join(changed)}): the accuracy "
                            "changes include a different bake or model, not only the runtime")
    if not base.raw or not new.raw:
        out.warnings.append("a result keeps medians only (swishbench.run/1 or pytest-benchmark without data): "
                            "its steps compare as inconclusive")
    common = [k for k in base.keys() if k in new.samples]
    missing = sorted(set(base.keys()) ^ set(new.keys()))
    if missing:
        out.warnings.append(f"{len(missing)} step(s) in only one result: "
                            + ", ".join(f"{c} {s}" for c, s in missing[:6]) + (" ..." if len(missing) > 6 else ""))
    if not common:
        out.warnings.append("no (column, step) in common: nothing to compare (another scene?)")
    for column, step in common:
        if (steps and step not in steps) or (columns and column not in columns):
            continue
        b = np.asarray(base.samples[(column, step)])
        n = np.asarray(new.samples[(column, step)]) / factor
        ratio, ci = ratio_ci(b, n) if min(len(b), len(n)) >= 2 else (float(np.median(n) / np.median(b)), None)
        p = p_value(b, n) if min(len(b), len(n)) >= 2 else None
        v, why = verdict(ratio, ci, p, threshold, alpha, len(b), len(n))
        out.steps.append(_with_acceptance(StepComparison(column, step, float(np.median(b)), float(np.median(n)),
                                                         len(b), len(n), ratio, ci, p, v, why), accepted))
    compare_accuracy(out, base.accuracy, new.accuracy, accepted, columns, tolerances)
    return out
