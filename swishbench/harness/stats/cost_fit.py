"""Fixed and marginal cost: time = a + b x players over a player sweep.

``per_player_us = median / players`` at one player count hides fixed costs (a launch, a
thread-pool wake-up, a graph replay), so that a frame of 1 player looks 30x dearer per
player than a frame of 93. Over the points of ``swishbench run --players``, each step's
median is fitted by ordinary least squares (``scipy.stats.linregress``): the intercept
``a`` is the fixed cost of a frame [us], the slope ``b`` the cost of one more player
[us/player], each with its standard error, and r^2 says how well a line describes the
step (a step whose cost per player changes with the count -- caches, a pool that fills
up -- shows a low r^2 and residuals of one sign at the ends).
"""

from __future__ import annotations

import math

MIN_POINTS = 2


def fit(players: list[int], median_us: list[float]) -> dict | None:
    """``a + b P`` through the points; None with fewer than MIN_POINTS distinct counts."""
    if len(set(players)) < MIN_POINTS:
        return None
    from scipy.stats import linregress

    if len(set(players)) == 2:  # a line through two points: exact, no error estimate
        (p0, t0), (p1, t1) = sorted(dict(zip(players, median_us)).items())
        slope = (t1 - t0) / (p1 - p0)
        return {"fixed_us": t0 - slope * p0, "per_player_us": slope, "r2": 1.0, "fixed_stderr_us": None,
                "per_player_stderr_us": None, "points": len(players)}
    r = linregress(players, median_us)
    stderr = lambda v: None if v is None or not math.isfinite(v) else float(v)  # noqa: E731
    return {"fixed_us": float(r.intercept), "per_player_us": float(r.slope), "r2": float(r.rvalue ** 2),
            "fixed_stderr_us": stderr(getattr(r, "intercept_stderr", None)), "per_player_stderr_us": stderr(r.stderr),
            "points": len(players)}


def fit_sweep(points: list[dict]) -> list[dict]:
    """One fit per (backend column, step) over the sweep's points (``swishbench.run`` sweep)."""
    series: dict[tuple[str, str], tuple[list[int], list[float]]] = {}
    for point in points:
        for b in point["backends"]:
            for row in b["stages"]:
                xs, ys = series.setdefault((b["name"], row["stage"]), ([], []))
                xs.append(int(row["players"]))
                ys.append(float(row["median_us"]))
    out = []
    for (name, step), (xs, ys) in series.items():
        f = fit(xs, ys)
        if f is not None:
            out.append({"backend": name, "stage": step, "players": xs, "median_us": ys, **f})
    return out
