"""XPBD cloth substep in torch, float64, on any torch device (CPU or CUDA).

The algorithm, the order of colours, constraints, collisions and friction, and the order
of the floating-point operations are those of :mod:`swishbench.kernels.numpy_xpbd` (read
its docstring): every line below mirrors one line there, and every elementwise op is
bit-identical to numpy's except torch's vectorised CPU float64 ``sqrt`` (Sleef), which is
not always correctly rounded (1 ulp), so results differ from the reference by ~1e-15 m
per pose rather than not at all. A colour is one vectorised
update over (batch, constraints of the colour); its constraints share no particle, so the
scatter (``index_add_``) writes every particle at most once and is deterministic on CUDA
too. Per-colour index tensors and everything that depends only on the model are built
once (:class:`XPBDModel`); the state stays on the device for all substeps of a frame.

Imported lazily (by :mod:`swishbench.backends.torch_backend`); it imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

F64 = torch.float64


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


@dataclass
class Colour:
    i: torch.Tensor  # (n,) int64 particle ids
    j: torch.Tensor
    lo: int
    hi: int
    wi: torch.Tensor  # (n,) inverse masses
    wj: torch.Tensor
    rest: torch.Tensor  # (n,) rest lengths
    alpha: torch.Tensor  # (n,) compliance / dt^2
    denom: torch.Tensor  # wi + wj + alpha, 1 where that is not positive
    denom_ok: torch.Tensor  # (n,) bool: wi + wj + alpha > 0


class XPBDModel:
    """A ClothModel's constants on ``device``, with per-colour index tensors."""

    def __init__(self, model, device: str):
        self.model, self.device = model, torch.device(device)
        s = model.settings
        self.dt = float(model.dt)
        self.iterations = int(s.iterations)
        self.thickness, self.friction = float(s.thickness), float(s.friction)

        def put(a, dtype=F64):
            return torch.as_tensor(np.ascontiguousarray(a)).to(device=self.device, dtype=dtype)

        self.gravity_dt = put(np.asarray(s.gravity, dtype=np.float64) * self.dt)  # as numpy: gravity * dt
        self.pinned = put(model.pinned, torch.int64)
        self.free = put(np.asarray(model.inv_mass) > 0.0, torch.bool)[None, :]
        self.n_constraints = len(model.rest_length)
        inv_mass = np.asarray(model.inv_mass, dtype=np.float64)
        alpha_tilde = np.asarray(model.compliance, dtype=np.float64) / (self.dt * self.dt)
        self.colours = []
        for k in range(model.n_colours):
            lo, hi = int(model.colour_offsets[k]), int(model.colour_offsets[k + 1])
            i, j = model.constraints[lo:hi, 0], model.constraints[lo:hi, 1]
            wi, wj, a = inv_mass[i], inv_mass[j], alpha_tilde[lo:hi]
            denom = wi + wj + a
            ok = denom > 0.0
            self.colours.append(Colour(
                i=put(i, torch.int64), j=put(j, torch.int64), lo=lo, hi=hi, wi=put(wi), wj=put(wj),
                rest=put(model.rest_length[lo:hi]), alpha=put(a), denom=put(np.where(ok, denom, 1.0)),
                denom_ok=put(ok, torch.bool),
            ))
        self.capsule_radii = [float(r) for r in np.asarray(model.capsule_radii)]
        self.box_half = [put(h) for h in np.asarray(model.box_half).reshape(-1, 3)]
        self.fallback = put(np.array([1.0, 0.0, 0.0]))
        self.eye = torch.eye(3, dtype=F64, device=self.device)


# ----------------------------------------------------------------------------- kernels
def project_constraints(x, lam, col: Colour):
    d = x.index_select(1, col.i) - x.index_select(1, col.j)
    length = torch.sqrt(_dot(d, d))
    c = length - col.rest
    ok = col.denom_ok & (length > 1e-12)
    lam_c = lam[:, col.lo:col.hi]
    dlam = torch.where(ok, (-c - col.alpha * lam_c) / col.denom, 0.0)
    lam_c += dlam
    n = d / torch.where(ok, length, 1.0)[..., None]
    x.index_add_(1, col.i, (col.wi * dlam)[..., None] * n)
    x.index_add_(1, col.j, (col.wj * dlam)[..., None] * n, alpha=-1)


def _friction(x, moved, normal, depth, contact, mu):
    tangential = moved - _dot(moved, normal)[..., None] * normal
    slip = torch.sqrt(_dot(tangential, tangential))
    limit = mu * depth
    scale = torch.where(slip > limit, limit / torch.where(slip > 0.0, slip, 1.0), 1.0)
    x -= torch.where(contact[..., None], scale[..., None] * tangential, 0.0)


def collide_capsule(x, x_prev, free, cap_prev, cap, radius, thickness, mu, fallback):
    a, b = cap[:, None, 0], cap[:, None, 1]
    ab = b - a
    s = torch.clamp(_dot(x - a, ab) / torch.clamp_min(_dot(ab, ab), 1e-30), 0.0, 1.0)
    q = a + s[..., None] * ab
    d = x - q
    dist = torch.sqrt(_dot(d, d))
    reach = radius + thickness
    contact = free & (dist < reach)
    normal = torch.where((dist > 1e-12)[..., None], d / torch.clamp_min(dist, 1e-12)[..., None], fallback)
    depth = torch.where(contact, reach - dist, 0.0)
    x += torch.where(contact[..., None], depth[..., None] * normal, 0.0)
    q_prev = cap_prev[:, None, 0] + s[..., None] * (cap_prev[:, None, 1] - cap_prev[:, None, 0])
    moved = (x - x_prev) - (q - q_prev)
    _friction(x, moved, normal, depth, contact, mu)


def _local(rel, R):
    """l = R^T rel per component: (B, N, 3) of rel (B, N, 3), R (B, 3, 3)."""
    return torch.stack([_dot(rel, R[:, None, :, k]) for k in range(3)], -1)


def _rotate(loc, R):
    """sum_k loc_k R[:, :, k] (numpy's ``sum`` starts from 0, which changes nothing but -0)."""
    return loc[..., 0:1] * R[:, None, :, 0] + loc[..., 1:2] * R[:, None, :, 1] + loc[..., 2:3] * R[:, None, :, 2]


def collide_box(x, x_prev, free, c_prev, R_prev, c, R, half, thickness, mu, eye):
    loc = _local(x - c[:, None], R)
    q = torch.clamp(loc, -half, half)
    diff = loc - q
    out_dist = torch.sqrt(_dot(diff, diff))
    inside = out_dist <= 0.0
    gap = half - torch.abs(loc)
    axis = torch.argmin(gap, dim=-1, keepdim=True)  # first minimum, as numpy
    sign = torch.where(torch.gather(loc, -1, axis)[..., 0] >= 0.0, 1.0, -1.0)
    n_in = eye[axis[..., 0]] * sign[..., None]
    d_in = torch.gather(gap, -1, axis)[..., 0] + thickness
    n_out = diff / torch.clamp_min(out_dist, 1e-30)[..., None]
    d_out = thickness - out_dist
    n_loc = torch.where(inside[..., None], n_in, n_out)
    depth_raw = torch.where(inside, d_in, d_out)
    contact = free & (depth_raw > 0.0)
    depth = torch.where(contact, depth_raw, 0.0)
    normal = _rotate(n_loc, R)
    x += torch.where(contact[..., None], depth[..., None] * normal, 0.0)
    loc_after = _local(x - c[:, None], R)
    carried = c_prev[:, None] + _rotate(loc_after, R_prev)
    moved = (x - x_prev) - (x - carried)
    _friction(x, moved, normal, depth, contact, mu)


def substep(x, v, x_prev, lam, m: XPBDModel, kin_prev, kin, damping: float) -> None:
    """One substep of (B, N, 3) float64 device tensors x, v in place (x_prev, lam: scratch).

    ``kin_prev``/``kin``: device tensors ``pins`` (B, Np, 3), ``capsules`` (B, Cc, 2, 3),
    ``box_centers`` (B, Cb, 3), ``box_rot`` (B, Cb, 3, 3) at the substep's start/end.
    """
    dt = m.dt
    v *= max(0.0, 1.0 - damping * dt)
    v += m.gravity_dt
    x_prev.copy_(x)
    x += v * dt
    x.index_copy_(1, m.pinned, kin["pins"])
    lam.zero_()
    for _ in range(m.iterations):
        for col in m.colours:
            project_constraints(x, lam, col)
    for k, radius in enumerate(m.capsule_radii):
        collide_capsule(x, x_prev, m.free, kin_prev["capsules"][:, k], kin["capsules"][:, k], radius,
                        m.thickness, m.friction, m.fallback)
    for k, half in enumerate(m.box_half):
        collide_box(x, x_prev, m.free, kin_prev["box_centers"][:, k], kin_prev["box_rot"][:, k],
                    kin["box_centers"][:, k], kin["box_rot"][:, k], half, m.thickness, m.friction, m.eye)
    torch.div(x - x_prev, dt, out=v)


def frame_on_device(xt: torch.Tensor, vt: torch.Tensor, m: XPBDModel, kinematics, damping: float) -> None:
    """Advance float64 tensors x, v (B, N, 3) on the model's device in place by one frame."""
    dev = m.device
    kin = {k: torch.as_tensor(np.ascontiguousarray(a, dtype=np.float64)).to(dev) for k, a in kinematics.items()}
    x_prev = torch.empty_like(xt)
    lam = torch.zeros((xt.shape[0], m.n_constraints), dtype=F64, device=dev)
    steps = kin["pins"].shape[0] - 1
    for s in range(steps):
        before = {k: a[s] for k, a in kin.items()}
        after = {k: a[s + 1] for k, a in kin.items()}
        substep(xt, vt, x_prev, lam, m, before, after, damping)
