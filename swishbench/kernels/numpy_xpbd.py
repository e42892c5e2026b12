"""XPBD cloth substep, numpy float64: the reference every other backend is checked against.

Macklin, Mueller, Chentanez, "XPBD: Position-Based Simulation of Compliant Constrained
Dynamics", MIG 2016; small steps (Macklin et al. 2019): many substeps, lambdas reset per
substep. One substep, batched over poses (leading axis B):

1. damp and integrate velocities, predict positions; attached particles follow the chest;
2. ``iterations`` Gauss-Seidel sweeps over the constraint colours (a colour is vectorised:
   its constraints share no particle, so this equals a sequential sweep);
3. collisions with the posed capsules and boxes (in collider order), pushing particles to
   ``thickness`` off the surface, with Coulomb friction against the collider's own motion;
4. velocities from the position change.

Every reduction is written per component, never through BLAS, so a pose's result is
independent of the batch it shares (BLAS blocking depends on array shapes).
"""

from __future__ import annotations

import numpy as np


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def project_constraints(x, lam, model, colour, alpha_tilde):
    lo, hi = model.colour_offsets[colour], model.colour_offsets[colour + 1]
    i, j = model.constraints[lo:hi, 0], model.constraints[lo:hi, 1]
    wi, wj = model.inv_mass[i], model.inv_mass[j]
    d = x[:, i] - x[:, j]
    length = np.sqrt(_dot(d, d))
    c = length - model.rest_length[lo:hi]
    a = alpha_tilde[lo:hi]
    denom = wi + wj + a
    ok = (denom > 0.0) & (length > 1e-12)
    dlam = np.where(ok, (-c - a * lam[:, lo:hi]) / np.where(ok, denom, 1.0), 0.0)
    lam[:, lo:hi] += dlam
    n = d / np.where(ok, length, 1.0)[..., None]
    x[:, i] += (wi * dlam)[..., None] * n
    x[:, j] -= (wj * dlam)[..., None] * n


def _friction(x, moved, normal, depth, contact, mu):
    """Remove tangential slip (``moved``: displacement relative to the collider) up to mu*depth
    (callers skip it when mu == 0: the update would subtract exact zeros)."""
    tangential = moved - _dot(moved, normal)[..., None] * normal
    slip = np.sqrt(_dot(tangential, tangential))
    limit = mu * depth
    scale = np.where(slip > limit, limit / np.where(slip > 0.0, slip, 1.0), 1.0)
    x -= np.where(contact[..., None], scale[..., None] * tangential, 0.0)


def collide_capsule(x, x_prev, free, cap_prev, cap, radius, thickness, mu):
    a, b = cap[:, None, 0], cap[:, None, 1]
    ab = b - a
    s = np.clip(_dot(x - a, ab) / np.maximum(_dot(ab, ab), 1e-30), 0.0, 1.0)
    q = a + s[..., None] * ab
    d = x - q
    dist = np.sqrt(_dot(d, d))
    reach = radius + thickness
    contact = free & (dist < reach)
    fallback = np.array([1.0, 0.0, 0.0])
    normal = np.where((dist > 1e-12)[..., None], d / np.maximum(dist, 1e-12)[..., None], fallback)
    depth = np.where(contact, reach - dist, 0.0)
    x += np.where(contact[..., None], depth[..., None] * normal, 0.0)
    if mu == 0.0:  # frictionless (the pin push-out): no slip to remove
        return
    q_prev = cap_prev[:, None, 0] + s[..., None] * (cap_prev[:, None, 1] - cap_prev[:, None, 0])
    moved = (x - x_prev) - (q - q_prev)
    _friction(x, moved, normal, depth, contact, mu)


def collide_box(x, x_prev, free, c_prev, R_prev, c, R, half, thickness, mu):
    # Local coordinates: l = R^T (x - c), per component so no BLAS is involved.
    rel = x - c[:, None]
    loc = np.stack([_dot(rel, R[:, None, :, k]) for k in range(3)], -1)
    q = np.clip(loc, -half, half)
    diff = loc - q
    out_dist = np.sqrt(_dot(diff, diff))
    inside = out_dist <= 0.0
    # Inside: leave through the nearest face. Outside: along the offset from the box.
    gap = half - np.abs(loc)
    axis = np.argmin(gap, axis=-1)
    sign = np.where(np.take_along_axis(loc, axis[..., None], -1)[..., 0] >= 0.0, 1.0, -1.0)
    n_in = np.eye(3)[axis] * sign[..., None]
    d_in = np.take_along_axis(gap, axis[..., None], -1)[..., 0] + thickness
    n_out = diff / np.maximum(out_dist, 1e-30)[..., None]
    d_out = thickness - out_dist
    n_loc = np.where(inside[..., None], n_in, n_out)
    depth_raw = np.where(inside, d_in, d_out)
    contact = free & (depth_raw > 0.0)
    depth = np.where(contact, depth_raw, 0.0)
    normal = sum(n_loc[..., k : k + 1] * R[:, None, :, k] for k in range(3))
    x += np.where(contact[..., None], depth[..., None] * normal, 0.0)
    if mu == 0.0:  # frictionless (the pin push-out): no slip to remove
        return
    # Where the contact point was a substep ago, carried by the box's motion.
    rel = x - c[:, None]
    loc_after = np.stack([_dot(rel, R[:, None, :, k]) for k in range(3)], -1)
    carried = c_prev[:, None] + sum(loc_after[..., k : k + 1] * R_prev[:, None, :, k] for k in range(3))
    moved = (x - x_prev) - (x - carried)
    _friction(x, moved, normal, depth, contact, mu)


def substep(x, v, model, kin_prev, kin, dt, damping):
    """Advance the batch (x, v: (B, N, 3), in place) by one substep of ``dt`` [s] with
    velocity damping rate ``damping`` [1/s].

    ``kin_prev``/``kin``: kinematic state at the substep's start/end, a mapping with
    ``pins`` (B, Np, 3), ``capsules`` (B, Cc, 2, 3), ``box_centers`` (B, Cb, 3),
    ``box_rot`` (B, Cb, 3, 3).
    """
    s = model.settings
    v *= max(0.0, 1.0 - damping * dt)
    v += np.asarray(s.gravity) * dt
    x_prev = x.copy()
    x += v * dt
    x[:, model.pinned] = kin["pins"]
    alpha_tilde = model.compliance / (dt * dt)
    lam = np.zeros((x.shape[0], len(model.rest_length)))
    for _ in range(s.iterations):
        for colour in range(model.n_colours):
            project_constraints(x, lam, model, colour, alpha_tilde)
    free = (model.inv_mass > 0.0)[None, :]
    for k in range(len(model.capsule_radii)):
        collide_capsule(
            x, x_prev, free, kin_prev["capsules"][:, k], kin["capsules"][:, k],
            model.capsule_radii[k], s.thickness, s.friction,
        )
    for k in range(len(model.box_half)):
        collide_box(
            x, x_prev, free, kin_prev["box_centers"][:, k], kin_prev["box_rot"][:, k],
            kin["box_centers"][:, k], kin["box_rot"][:, k], model.box_half[k], s.thickness, s.friction,
        )
    v[...] = (x - x_prev) / dt
