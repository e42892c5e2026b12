"""Guaranteed bounds on SwishNet's activations over every input it can be given.

The network's input is clamped to the trained feature box before it is standardised
(:func:`swishbench.kernels.numpy_runtime.inference`), so its input lies in a known box
whatever the pose or drama factor. Interval arithmetic through the layers (centre and
radius: ``W c + b`` and ``|W| r``; the activation applied to the interval's ends, with
the interior minimum of silu and gelu) bounds every hidden unit and output. A runtime
that stores activations in a format of small range (float16: largest finite 65504)
checks the bound at construction and refuses a model that could overflow, instead of
returning inf at some pose. The bound is loose (it ignores correlations between units),
never wrong.
"""

from __future__ import annotations

import numpy as np

# Interior minima of the non-monotone activations: (where, value).
_MINIMA = {"silu": (-1.2784645, -0.2784645), "gelu": (-0.7517916, -0.1699709)}
FORMAT_MAX = {"float16": 65504.0, "bfloat16": 3.3895e38, "float32": 3.4028e38, "float64": 1.7977e308}


def _activate(name: str, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from swishbench.kernels.numpy_runtime import activation

    a, b = activation(name, lo), activation(name, hi)
    low, high = np.minimum(a, b), np.maximum(a, b)
    if name in _MINIMA:
        where, value = _MINIMA[name]
        low = np.where((lo < where) & (hi > where), value, low)
    return low, high


def layer_bounds(model) -> list[tuple[np.ndarray, np.ndarray]]:
    """(low, high) of every layer's output (hidden layers after the activation; the last
    one times ``weight_scale``: the PCA weights)."""
    lo = (np.asarray(model.feature_min) - model.feature_mean) / model.feature_std
    hi = (np.asarray(model.feature_max) - model.feature_mean) / model.feature_std
    out = []
    last = len(model.net_weights) - 1
    for k, (W, b) in enumerate(zip(model.net_weights, model.net_biases)):
        c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
        centre, radius = W @ c + b, np.abs(W) @ r
        lo, hi = centre - radius, centre + radius
        if k < last:
            lo, hi = _activate(model.activation, lo, hi)
        else:
            lo, hi = lo * model.weight_scale, hi * model.weight_scale
        out.append((lo, hi))
    return out


def activation_bound(model, hidden: bool = True) -> float:
    """The largest magnitude any hidden activation (``hidden``) or output can take."""
    bounds = layer_bounds(model)
    layers = bounds if hidden else bounds[-1:]
    return float(max(max(np.abs(lo).max(), np.abs(hi).max()) for lo, hi in layers))


def check_range(model, dtype: str, where: str, hidden: bool = True) -> None:
    """Raise :class:`NumericRangeError` if the activations ``where`` stores in ``dtype`` can overflow."""
    from swishbench.errors import NumericRangeError

    limit = FORMAT_MAX.get(dtype)
    if limit is None or limit > 1e30:
        return
    bound = activation_bound(model, hidden)
    if not bound < limit:
        what = "hidden activations and outputs" if hidden else "outputs (PCA weights)"
        raise NumericRangeError(
            f"{where}: SwishNet's {what} can reach {bound:.4g} over the trained input box (interval bound), "
            f"beyond {dtype}'s largest finite value {limit:g}; use float32 or bfloat16 for this model")
