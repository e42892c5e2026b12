"""Example swishbench backend: the four runtime stages in numpy float32."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend
from swishbench.backends.base import HostRuntime, row_blocks
from swishbench.rig import Skeleton


def _rotation_vectors(q):
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return q[..., 1:] * np.where(s > 1e-7, angle / np.maximum(s, 1e-30), 2.0)


ACTIVATIONS = {
    "relu": lambda x: np.maximum(x, 0),
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0))),
    "tanh": np.tanh,
    "silu": lambda x: x / (1 + np.exp(-x)),
}


class ExampleRuntime(HostRuntime):
    np_dtype = np.float32

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        m, f = self.model, np.float32
        self.w = [a.astype(f) for a in m.net_weights]
        self.b = [a.astype(f) for a in m.net_biases]
        self.basis, self.mean = m.pca_basis.astype(f), m.pca_mean.astype(f)
        self.keys = m.db_keys.astype(f)
        self.codebook = m.vq_codebook.astype(f) / f(127.5) - f(1)
        self.skeleton = Skeleton(m.joint_heights, m.top)

    def inference(self):
        m, q = self.model, self.buffers["rotations"].astype(np.float64)
        # the drama factor scales the rotation vectors (never re-wrapped past 180 deg)
        feats = np.clip(self.drama * _rotation_vectors(q).reshape(len(q), -1), m.feature_min, m.feature_max)
        h = ((feats - m.feature_mean) / m.feature_std).astype(np.float32)
        for k, (W, b) in enumerate(zip(self.w, self.b)):
            h = h @ W.T + b
            if k < len(self.w) - 1:
                h = ACTIVATIONS[m.activation](h)
        self.buffers["weights"][...] = h * np.float32(m.weight_scale)

    def deform(self):
        buf = self.buffers
        rotations, weights = self.inputs("deform")  # the mesh players' rows (Runtime Layout)
        for r in row_blocks(len(weights), BLOCK):  # a block of players at a time: bounded temporaries
            buf["offsets"][r], buf["positions"][r], buf["normals"][r] = self._deform(rotations[r], weights[r])

    def _deform(self, rotations, weights):
        m = self.model
        offsets = (self.mean + weights @ self.basis).reshape(len(weights), -1, 3)
        R, t = self.skeleton.world_transforms(rotations.astype(np.float64))
        A = np.einsum("nj,pjab->pnab", m.skin_weights, R).astype(np.float32)
        bias = np.einsum("nj,pja->pna", m.skin_weights, t).astype(np.float32)
        pos = np.einsum("pnab,pnb->pna", A, m.rest.astype(np.float32) + offsets) + bias
        p0, p1, p2 = (pos[:, m.faces[:, k]] for k in range(3))
        face_n = np.cross(p1 - p0, p2 - p0)
        acc = np.zeros((len(pos), int(m.weld.max()) + 1, 3), np.float32)
        for k in range(3):
            np.add.at(acc, (slice(None), m.weld[m.faces[:, k]]), face_n)
        n = acc[:, m.weld]
        return offsets, pos, n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)

    def select(self):
        w = self.inputs("select")[1]  # the normal-map players' rows
        d = (self.keys * self.keys).sum(1)[None] - 2 * w @ self.keys.T
        self.buffers["index"][...] = np.argmin(d, axis=1)

    def unpack(self):
        m, buf = self.model, self.buffers
        h, w = m.map_shape
        d = np.float32(self.decay)
        for r in row_blocks(len(buf["index"]), BLOCK):
            blocks = self.codebook[m.vq_indices[buf["index"][r]]]  # (P, nby, nbx, b, b, 2)
            p, nby, nbx, bh, bw, c = blocks.shape
            decoded = blocks.transpose(0, 1, 3, 2, 4, 5).reshape(p, nby * bh, nbx * bw, c)[:, :h, :w]
            buf["textures"][r] = decoded if self.decay == 0.0 else (1 - d) * decoded + d * buf["textures"][r]


BLOCK = 512  # players a stage works on at once


class ExampleBackend(Backend):
    name = "example"
    dtypes = ("float32",)
    stages = ("inference", "deform", "select", "unpack")
    notes = "example plugin: numpy float32"
    xfail = {}

    @classmethod
    def framework_version(cls) -> str:
        from importlib.metadata import version

        return version("swishbench-example")

    runtime_class = ExampleRuntime  # the template Backend.runtime() checks stages, device, dtype

    def check_model(self, model):
        if model.activation not in ACTIVATIONS:
            from swishbench.backends.base import CapabilityError

            raise CapabilityError(f"backend 'example', stage 'inference': activation '{model.activation}' "
                                  f"is not supported; supported: {', '.join(ACTIVATIONS)}")
