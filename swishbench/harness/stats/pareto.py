"""Pareto fronts and budget queries over a sweep's points.

Both objectives are minimised (a cost: microseconds per player or bytes; an error: mm or
degrees). A point is on the front when no other point is at least as good on both and
better on one; points equal on both are all on the front (neither dominates). Points
missing either value (a mesh-only scene has no normal error) are left out of that front.
"""

from __future__ import annotations

from typing import Callable, Sequence


def pareto_front(points: Sequence, cost: Callable, error: Callable) -> list[bool]:
    """``[on the front?]`` per point, for objectives ``cost(point)`` and ``error(point)``."""
    values = [(cost(p), error(p)) for p in points]
    out = []
    for i, (c, e) in enumerate(values):
        if c is None or e is None:
            out.append(False)
            continue
        dominated = any(c2 is not None and e2 is not None and c2 <= c and e2 <= e and (c2 < c or e2 < e)
                        for j, (c2, e2) in enumerate(values) if j != i)
        out.append(not dominated)
    return out


def fastest_within(points: Sequence, cost: Callable, error: Callable, budget: float):
    """The cheapest point whose error is within ``budget`` (ties: the smaller error), or None."""
    ok = [p for p in points if error(p) is not None and cost(p) is not None and error(p) <= budget]
    return min(ok, key=lambda p: (cost(p), error(p))) if ok else None


def most_accurate_within(points: Sequence, cost: Callable, error: Callable, budget: float):
    """The smallest-error point whose cost is within ``budget`` (ties: the cheaper), or None."""
    ok = [p for p in points if error(p) is not None and cost(p) is not None and cost(p) <= budget]
    return min(ok, key=lambda p: (error(p), cost(p))) if ok else None
