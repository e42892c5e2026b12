"""Host-side layouts of the model's constants shared by the fused GPU kernels (warp's
fused plan, kernels/warp_fused.py, and the torch backend's Triton kernels,
kernels/triton_runtime.py): numpy only, no framework import."""

import numpy as np

FEATURES_PAD = 16  # first layer's inputs, zero-padded
MAXF_ALIGN = 4  # a weld id's corner triples, padded to a multiple of this


def round_up(n, multiple):
    return -(-int(n) // multiple) * multiple


def weld_adjacency(faces, weld):
    """CSR of the faces around each weld id: ``start`` (ids + 1,), ``corners`` (nnz, 3).

    A face is listed once per corner whose weld id is u (so a face with two corners of
    one id counts twice, as the reference's incidence matrix does), in face order."""
    faces = np.asarray(faces, dtype=np.int64)
    weld = np.asarray(weld, dtype=np.int64)
    owner = weld[faces].ravel()  # weld id of each corner, face-major
    order = np.argsort(owner, kind="stable")
    start = np.zeros(int(weld.max()) + 2, dtype=np.int32)
    start[1:] = np.cumsum(np.bincount(owner, minlength=int(weld.max()) + 1))
    corners = faces[order // 3]
    return start, np.ascontiguousarray(corners, dtype=np.int32)


def padded_adjacency(faces, weld):
    """:func:`weld_adjacency` as one row a weld id: (ids, MAXF, 3) corner triples in CSR
    order, padded to MAXF (the largest count, rounded up to MAXF_ALIGN) with (0, 0, 0),
    whose cross product is exactly zero, so the normals kernel's loop has a compile-time
    trip count."""
    start, corners = weld_adjacency(faces, weld)
    counts = np.diff(start)
    maxf = round_up(max(int(counts.max()), 1), MAXF_ALIGN)
    adj = np.zeros((len(counts), maxf, 3), dtype=np.int32)
    slot = np.arange(len(corners)) - np.repeat(start[:-1], counts)
    adj[np.repeat(np.arange(len(counts)), counts), slot] = corners
    return adj


def padded_mlp(model, hidden):
    """SwishNet's layers as zero-padded (in, out) matrices and bias rows.

    Returns w_in (FEATURES_PAD, hidden), b_in (1, hidden), w_hidden (max(1, L-1) *
    hidden, hidden), b_hidden (max(1, L-1), hidden), n_hidden (L-1), w_out (hidden, K),
    b_out (1, K) for L hidden layers. Padded units have zero weights in and out, so they
    never change a result."""
    weights, biases = model.net_weights, model.net_biases
    n_hidden = len(weights) - 2
    w_in = np.zeros((FEATURES_PAD, hidden))
    w_in[: weights[0].shape[1], : weights[0].shape[0]] = weights[0].T
    b_in = np.zeros((1, hidden))
    b_in[0, : len(biases[0])] = biases[0]
    w_hidden = np.zeros((max(1, n_hidden) * hidden, hidden))
    b_hidden = np.zeros((max(1, n_hidden), hidden))
    for i in range(n_hidden):
        W = weights[i + 1]
        w_hidden[i * hidden : i * hidden + W.shape[1], : W.shape[0]] = W.T
        b_hidden[i, : len(biases[i + 1])] = biases[i + 1]
    w_out = np.zeros((hidden, weights[-1].shape[0]))
    w_out[: weights[-1].shape[1]] = weights[-1].T
    b_out = np.asarray(biases[-1], dtype=np.float64)[None, :]
    return w_in, b_in, w_hidden, b_hidden, n_hidden, w_out, b_out
