"""The ``dynamics`` stage, numpy float64: the oracle of secondary motion.

A small recurrent model in the PCA subspace (Holden et al. 2019's formulation: the
subspace state of the last two frames and the bones' velocities in, the next state out)
adds the dynamic residual to the stateless weights inference wrote. Per player it keeps a
state row (:func:`state_width` values):

    [ r(t-1) (K) | r(t-2) (K) | f(t-1) (12) | f(t-2) (12) | warm (1) ]

r: the residual it added to the weights [m, PCA weights]; f: the SwishNet features (rotation
vectors of the four spine joints [rad], without the drama factor); warm: 0 for a player whose
history is unknown (new, reset or teleported), 1 after its first frame.

One frame, per player (inputs: rotations, the stateless weights w):

1. f = features(rotations). A cold player (warm = 0), one whose features moved more than
   ``teleport_rad`` in one frame (a teleport, a cut), or one whose state is not all finite,
   restarts: f(t-1) = f(t-2) = f and
   r(t-1) = r(t-2) = 0, as if it had stood still in this pose (the warm-start rule).
2. v0 = (f - f(t-1)) fps, v1 = (f(t-1) - f(t-2)) fps [rad/s], each clamped to
   +-``velocity_limit`` (the trained range: a 10x speed-up is read as the fastest motion
   trained on, never extrapolated).
3. x = [r(t-1) / s, r(t-2) / s, v0 / velocity_std, v1 / velocity_std,
   (clamp(f, feature_min, feature_max) - feature_mean) / feature_std], s = ``residual_scale``:
   a pose past the trained ones is read at the edge of the trained box, as inference reads it.
4. r = clamp(s (skip . x + skip_bias + mlp(x)), +-``residual_limit``): a linear
   (damped-oscillator) part and a nonlinear correction; the clamp bounds the state whatever
   the input, so no rollout can grow without limit.
5. w += r; the state becomes [r, r(t-1), f, f(t-1), 1].

The drama factor scales the stateless weights only (inference's input); the residual is
added after it, from the undramatised motion. The temporal filter (unpack) is unchanged.
"""

from __future__ import annotations

import numpy as np

from swishbench.kernels.numpy_runtime import features, mlp, validate_rotations

N_FEATURES = 12


def state_width(components: int) -> int:
    """Values of one player's dynamics state for a basis of ``components``."""
    return 2 * components + 2 * N_FEATURES + 1


def input_width(components: int) -> int:
    """Width of the recurrent model's input x."""
    return 2 * components + 3 * N_FEATURES


def split_state(state: np.ndarray, components: int):
    """Views of a state block (P, state_width): r1, r2 (P, K), f1, f2 (P, 12), warm (P,)."""
    k, f = components, N_FEATURES
    return (state[:, :k], state[:, k:2 * k], state[:, 2 * k:2 * k + f], state[:, 2 * k + f:2 * k + 2 * f],
            state[:, 2 * k + 2 * f])


def model_input(r1, r2, f, f1, f2, dyn) -> np.ndarray:
    """x (P, input_width) of step 3 (velocities clamped as in step 2)."""
    lim = dyn.velocity_limit
    v0 = np.clip((f - f1) * dyn.fps, -lim, lim)
    v1 = np.clip((f1 - f2) * dyn.fps, -lim, lim)
    s = dyn.residual_scale
    pose = np.clip(f, dyn.feature_min, dyn.feature_max)
    return np.concatenate([r1 / s, r2 / s, v0 / dyn.velocity_std, v1 / dyn.velocity_std,
                           (pose - dyn.feature_mean) / dyn.feature_std], axis=1)


def residual(x: np.ndarray, dyn) -> np.ndarray:
    """r (P, K) of step 4 from x (P, input_width)."""
    y = x @ dyn.skip_weight.T + dyn.skip_bias + mlp(x, dyn.net_weights, dyn.net_biases, dyn.activation)
    return np.clip(dyn.residual_scale * y, -dyn.residual_limit, dyn.residual_limit)


def restart(f: np.ndarray, state: np.ndarray, teleport_rad: float) -> np.ndarray:
    """Which players restart this frame (P,) bool: cold, moved more than ``teleport_rad``
    (any feature), or with a state that is not all finite (so a NaN never persists)."""
    k = (state.shape[1] - 2 * N_FEATURES - 1) // 2
    f1, warm = state[:, 2 * k:2 * k + N_FEATURES], state[:, -1]
    with np.errstate(invalid="ignore"):
        moved = np.all(np.abs(f - f1) <= teleport_rad, axis=1)  # False for a jump and for a NaN
    return (warm == 0.0) | ~moved | ~np.isfinite(state).all(axis=1)


def dynamics(rotations: np.ndarray, weights: np.ndarray, state: np.ndarray, dyn) -> tuple[np.ndarray, np.ndarray]:
    """One frame of the stage: (weights + r, the new state), float64; ``dyn`` is a model's
    :class:`~swishbench.pipeline.learn.model.DynamicsWeights`. Inputs are not modified."""
    q = validate_rotations(rotations, stage="dynamics")
    k = weights.shape[1]
    if state.shape != (len(q), state_width(k)):
        raise ValueError(f"dynamics: state must be (players, {state_width(k)}), got {state.shape}")
    f = features(q)
    r1, r2, f1, f2, warm = (np.array(a, dtype=np.float64) for a in split_state(state, k))
    cold = restart(f, state, dyn.teleport_rad)
    r1[cold], r2[cold], f1[cold], f2[cold] = 0.0, 0.0, f[cold], f[cold]
    r = residual(model_input(r1, r2, f, f1, f2, dyn), dyn)
    new_state = np.concatenate([r, r1, f, f1, np.ones((len(q), 1))], axis=1)
    return weights + r, new_state


def rollout(rotations: np.ndarray, weights: np.ndarray, dyn) -> np.ndarray:
    """The residuals (T, P, K) of frames ``rotations`` (T, P, 4, 4) from a cold start,
    ``weights`` (T, P, K) the stateless weights: the stage run frame by frame."""
    t, p, k = weights.shape
    state = np.zeros((p, state_width(k)))
    out = np.empty_like(weights, dtype=np.float64)
    for i in range(t):
        w, state = dynamics(rotations[i], weights[i], state, dyn)
        out[i] = w - weights[i]
    return out
