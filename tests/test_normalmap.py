"""Tests for swishbench.pipeline.bake.normalmap: rasteriser, spectral gradients, tangent normals."""

import importlib.util

import numpy as np
import pytest

from swishbench.errors import SwishbenchError
from swishbench.pipeline.bake.normalmap import (
    UVRasterizer,
    angular_error_deg,
    fft_backend_name,
    finite_difference_gradient,
    spectral_gradient,
    tangent_normals,
)

HAVE_PYFFTW = importlib.util.find_spec("pyfftw") is not None


def texel_grid(h, w):
    """(U, V) texel-centre coordinates, shape (H, W) each; row i <-> v, column j <-> u."""
    u = (np.arange(w) + 0.5) / w
    v = (np.arange(h) + 0.5) / h
    return np.meshgrid(u, v, indexing="xy")


def modal_field(h, w, rng, n_terms=2, kmax=None, mmax=None, periodic_u=True):
    """Random sum of modes exactly representable on the grid; returns (f, df/du, df/dv)."""
    U, V = texel_grid(h, w)
    kmax = kmax or (w // 2 - 1 if periodic_u else w - 1)
    mmax = mmax or h - 1
    f, fu, fv = np.zeros((h, w)), np.zeros((h, w)), np.zeros((h, w))
    for _ in range(n_terms):
        amp = rng.uniform(0.5, 1.5) * rng.choice([-1, 1])
        k, m = int(rng.integers(1, kmax + 1)), int(rng.integers(1, mmax + 1))
        cv, dcv = np.cos(np.pi * m * V), -np.pi * m * np.sin(np.pi * m * V)
        if periodic_u:
            phi = rng.uniform(0, 2 * np.pi)
            su, dsu = np.sin(2 * np.pi * k * U + phi), 2 * np.pi * k * np.cos(2 * np.pi * k * U + phi)
        else:
            su, dsu = np.cos(np.pi * k * U), -np.pi * k * np.sin(np.pi * k * U)
        f += amp * su * cv
        fu += amp * dsu * cv
        fv += amp * su * dcv
    return f, fu, fv


def rel_err(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def analytic_normals(fu, fv, su, sv):
    gx, gy = -fu / su, -fv / sv
    n = np.sqrt(1 + gx**2 + gy**2)
    return np.stack([gx / n, gy / n], axis=-1)


# ---------------------------------------------------------------- spectral gradient

@pytest.mark.parametrize("shape", [(64, 64), (48, 80), (352, 360), (360, 352), (33, 47)])
@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_spectral_gradient_analytic_periodic(shape, backend):
    rng = np.random.default_rng([1, *shape])
    f, fu, fv = modal_field(*shape, rng)
    gu, gv = spectral_gradient(f, periodic_u=True, backend=backend)
    assert gu.shape == gv.shape == shape and gu.dtype == np.float64
    assert rel_err(gu, fu) < 1e-9
    assert rel_err(gv, fv) < 1e-9


@pytest.mark.parametrize("shape", [(64, 64), (48, 80), (41, 30)])
def test_spectral_gradient_analytic_nonperiodic(shape):
    rng = np.random.default_rng([2, *shape])
    h, w = shape
    U, V = texel_grid(h, w)
    a, b = int(rng.integers(1, w)), int(rng.integers(1, h))
    amp = rng.uniform(0.5, 2.0)
    f = amp * np.cos(np.pi * a * U) * np.cos(np.pi * b * V)
    f2, f2u, f2v = modal_field(h, w, rng, periodic_u=False)
    fu = -amp * np.pi * a * np.sin(np.pi * a * U) * np.cos(np.pi * b * V) + f2u
    fv = -amp * np.pi * b * np.cos(np.pi * a * U) * np.sin(np.pi * b * V) + f2v
    gu, gv = spectral_gradient(f + f2, periodic_u=False)
    assert rel_err(gu, fu) < 1e-9
    assert rel_err(gv, fv) < 1e-9
    # the same field is not periodic in u: treating it as periodic must be visibly wrong
    gu_wrong, _ = spectral_gradient(np.cos(np.pi * U) * np.cos(np.pi * b * V), periodic_u=True)
    assert rel_err(gu_wrong, -np.pi * np.sin(np.pi * U) * np.cos(np.pi * b * V)) > 1e-2


def test_spectral_gradient_batch_matches_single():
    rng = np.random.default_rng(3)
    fields = rng.standard_normal((3, 24, 40))
    gu, gv = spectral_gradient(fields)
    for i in range(3):
        su, sv = spectral_gradient(fields[i])
        np.testing.assert_allclose(gu[i], su, rtol=0, atol=1e-11)
        np.testing.assert_allclose(gv[i], sv, rtol=0, atol=1e-11)


@pytest.mark.parametrize("periodic_u", [True, False])
def test_finite_differences_converge_second_order_to_spectral(periodic_u):
    """Smooth band-limited field: |FD - exact| <= C h^2 with C from the third derivative,
    and doubling the resolution divides the error by ~4."""
    rng = np.random.default_rng(4 + periodic_u)
    modes = [(rng.uniform(0.5, 1.5), int(rng.integers(1, 4)), int(rng.integers(1, 4)), rng.uniform(0, 6.3))
             for _ in range(3)]

    def sample(n):
        U, V = texel_grid(n, n + 8)
        f = np.zeros_like(U)
        for amp, k, m, phi in modes:
            fu_part = np.sin(2 * np.pi * k * U + phi) if periodic_u else np.cos(np.pi * k * U)
            f += amp * fu_part * np.cos(np.pi * m * V)
        return f

    wk = (lambda k: 2 * np.pi * k) if periodic_u else (lambda k: np.pi * k)
    d3_u = sum(abs(a) * wk(k) ** 3 for a, k, m, _ in modes)
    d3_v = sum(abs(a) * (np.pi * m) ** 3 for a, k, m, _ in modes)
    errs = []
    for n in (32, 64, 128, 256):
        f = sample(n)
        su, sv = spectral_gradient(f, periodic_u=periodic_u)
        fu, fv = finite_difference_gradient(f, periodic_u=periodic_u)
        eu, ev = np.max(np.abs(fu - su)), np.max(np.abs(fv - sv))
        # one-sided 2nd-order border stencil: error h^2/3 f'''; central: h^2/6 f''' (+ higher order)
        cu = 1 / 6 if periodic_u else 1 / 3
        assert eu <= 1.2 * cu * d3_u / (n + 8) ** 2
        assert ev <= 1.2 / 3 * d3_v / n**2
        errs.append(max(eu, ev))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all(ratios[1:] > 3.4) and np.all(ratios[1:] < 4.6), ratios


@pytest.mark.skipif(not HAVE_PYFFTW, reason="pyfftw not installed (optional, GPL FFTW); numpy.fft is the fallback")
@pytest.mark.parametrize("periodic_u", [True, False])
def test_pyfftw_and_numpy_backends_agree(periodic_u):
    rng = np.random.default_rng(6)
    field = rng.standard_normal((2, 352, 360))
    a = spectral_gradient(field, periodic_u, backend="numpy")
    b = spectral_gradient(field, periodic_u, backend="pyfftw")
    for x, y in zip(a, b):
        assert np.max(np.abs(x - y)) <= 1e-10 * np.max(np.abs(x))
    assert fft_backend_name("pyfftw").startswith("pyfftw")
    assert fft_backend_name("numpy").startswith("numpy")
    na = tangent_normals(field * 1e-3, 0.5, 0.7, periodic_u, backend="numpy")
    nb = tangent_normals(field * 1e-3, 0.5, 0.7, periodic_u, backend="pyfftw")
    assert np.max(np.abs(na - nb)) <= 1e-6


def test_bad_backend_raises():
    with pytest.raises(SwishbenchError, match="backend"):
        spectral_gradient(np.ones((4, 4)), backend="cufft")
    with pytest.raises(SwishbenchError, match="backend"):
        fft_backend_name("mkl")


# ---------------------------------------------------------------- tangent normals

@pytest.mark.parametrize("shape", [(64, 64), (48, 80), (352, 360)])
def test_tangent_normals_match_analytic(shape):
    rng = np.random.default_rng([7, *shape])
    h, w = shape
    f, fu, fv = modal_field(h, w, rng, kmax=min(6, w // 2 - 1), mmax=min(6, h - 1))
    # metres: amplitude ~1 cm, slopes of order 1 on a 0.8 m x 0.45 m UV chart
    amp = 0.01 * rng.uniform(0.5, 1.0)
    su, sv = rng.uniform(0.6, 0.9), rng.uniform(0.3, 0.5)
    ref = analytic_normals(amp * fu, amp * fv, su, sv)
    n64 = tangent_normals(amp * f, su, sv, dtype=np.float64)
    assert angular_error_deg(n64, ref).max() < 1e-6
    n32 = tangent_normals(amp * f, su, sv)
    assert n32.dtype == np.float32 and n32.shape == (h, w, 2)
    assert np.all(np.isfinite(n32)) and np.all(np.abs(n32) <= 1)
    # float32 storage alone costs ~eps32/z rad (~1e-5 deg at these slopes): bound accordingly
    assert angular_error_deg(n32, ref).max() < 3e-5
    # the scales are actually applied: swapping them changes the answer
    assert angular_error_deg(tangent_normals(amp * f, sv, su, dtype=np.float64), ref).max() > 1e-2


def test_tangent_normals_spatially_varying_scale_and_batch():
    rng = np.random.default_rng(8)
    h, w = 48, 80
    U, V = texel_grid(h, w)
    su = 0.5 + 0.2 * np.cos(np.pi * V) * rng.uniform(0.5, 1)
    sv = 0.4 + 0.1 * np.sin(2 * np.pi * U) ** 2
    fields = [modal_field(h, w, rng, kmax=5, mmax=5) for _ in range(3)]
    heights = 0.01 * np.stack([f for f, _, _ in fields])
    out = tangent_normals(heights, su, sv, dtype=np.float64)
    assert out.shape == (3, h, w, 2)
    for i, (_, fu, fv) in enumerate(fields):
        ref = analytic_normals(0.01 * fu, 0.01 * fv, su, sv)
        assert angular_error_deg(out[i], ref).max() < 1e-6
    # scale varying only along v as an (H, 1) column broadcasts
    col = tangent_normals(heights[0], su[:, :1], 0.4, dtype=np.float64)
    full = tangent_normals(heights[0], np.broadcast_to(su[:, :1], (h, w)), 0.4, dtype=np.float64)
    np.testing.assert_array_equal(col, full)


def test_tangent_normals_never_nan():
    rng = np.random.default_rng(9)
    for amp in (1e-3, 1.0, 1e150, 1e300):
        out = tangent_normals(amp * rng.standard_normal((2, 32, 40)), 1e-3, 0.5)
        assert out.dtype == np.float32
        assert np.all(np.isfinite(out))
        assert np.all(np.abs(out) <= 1)
        assert np.all(np.sum(out.astype(np.float64) ** 2, -1) <= 1 + 1e-6)


def _one_nan(a):
    a = a.copy()
    a[3, 4] = np.nan
    return a


@pytest.mark.parametrize("change,name", [
    (dict(height=_one_nan), "height"),
    (dict(height=lambda a: a[0]), "height"),
    (dict(scale_u=0.0), "scale_u"),
    (dict(scale_v=-np.ones((8, 8))), "scale_v"),
    (dict(scale_u=np.ones((3, 5))), "scale_u"),
    (dict(scale_v=np.inf), "scale_v"),
])
def test_tangent_normals_validation(change, name):
    rng = np.random.default_rng(10)
    args = dict(height=rng.standard_normal((8, 8)), scale_u=0.5, scale_v=0.5)
    for key, val in change.items():
        args[key] = val(args[key]) if callable(val) else val
    with pytest.raises(SwishbenchError, match=name):
        tangent_normals(**args)


# ---------------------------------------------------------------- angular error

def test_angular_error_identical_is_zero():
    rng = np.random.default_rng(11)
    n = rng.standard_normal((16, 20, 3))
    n[..., 2] = np.abs(n[..., 2]) + 0.1
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    err = angular_error_deg(n[..., :2], n[..., :2])
    assert err.dtype == np.float64 and err.shape == (16, 20)
    assert np.all(err == 0)


def test_angular_error_known_angle():
    rng = np.random.default_rng(12)
    alpha, beta = rng.uniform(0.0, 1.2, 50), rng.uniform(0.0, 1.2, 50)
    psi = rng.uniform(0, 2 * np.pi, 50)   # common azimuth: both normals in one vertical plane
    d = np.stack([np.cos(psi), np.sin(psi)], -1)
    n_a = np.sin(alpha)[:, None] * d
    n_b = -np.sin(beta)[:, None] * d
    np.testing.assert_allclose(angular_error_deg(n_a, n_b), np.degrees(alpha + beta), rtol=0, atol=1e-9)
    tiny = 1e-9   # small-angle accuracy (arccos of the dot product would return 0 or ~1e-6 deg)
    np.testing.assert_allclose(angular_error_deg(np.array([[0.3, 0.0]]), np.array([[0.3 + tiny, 0.0]])),
                               np.degrees(tiny / np.sqrt(1 - 0.09)), rtol=1e-5)
    with pytest.raises(SwishbenchError, match="n_a"):
        angular_error_deg(np.zeros((4, 2)), np.zeros((4, 3)))


# ---------------------------------------------------------------- rasteriser

def grid_mesh(nu, nv, rng, jitter=0.25):
    """(nu+1) x (nv+1) grid over the unit square, interior vertices jittered, two triangles
    per cell with random diagonal and random winding."""
    a, b = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    uv = np.stack([a / nu, b / nv], -1).astype(np.float64)
    inner = (a > 0) & (a < nu) & (b > 0) & (b < nv)
    uv[inner] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) / [nu, nv]
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    p00, p10, p11, p01 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    diag = rng.random(p00.size) < 0.5
    t1 = np.where(diag[:, None], np.stack([p00, p10, p11], 1), np.stack([p00, p10, p01], 1))
    t2 = np.where(diag[:, None], np.stack([p00, p11, p01], 1), np.stack([p10, p11, p01], 1))
    faces = np.concatenate([t1, t2])
    flip = rng.random(len(faces)) < 0.5
    faces[flip] = faces[flip][:, ::-1]
    return uv.reshape(-1, 2), faces


def unweld(uv, faces):
    return uv[faces].reshape(-1, 2), np.arange(faces.size).reshape(-1, 3)


def brute_force_barycentrics(uv, faces, h, w):
    """Per texel: list of (face, bary) for every triangle whose closure contains the centre."""
    U, V = texel_grid(h, w)
    x, y = U.ravel() * w - 0.5, V.ravel() * h - 0.5
    p = np.stack([uv[:, 0] * w - 0.5, uv[:, 1] * h - 0.5], 1)
    hits = [[] for _ in range(h * w)]
    for fi, (i0, i1, i2) in enumerate(faces):
        (x0, y0), (x1, y1), (x2, y2) = p[i0], p[i1], p[i2]
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        l0 = ((y1 - y2) * (x - x2) + (x2 - x1) * (y - y2)) / det
        l1 = ((y2 - y0) * (x - x2) + (x0 - x2) * (y - y2)) / det
        bary = np.stack([l0, l1, 1 - l0 - l1], 1)
        for t in np.flatnonzero(bary.min(1) >= -1e-12):
            hits[t].append((fi, bary[t]))
    return hits


def test_rasterizer_reproduces_linear_function():
    rng = np.random.default_rng(13)
    uv, faces = grid_mesh(30, 22, rng)
    h, w = 48, 80
    r = UVRasterizer(uv, faces, h, w)
    assert r.uncovered == 0 and r.covered.all() and r.overlapped == 0
    assert r.weights.shape == (h * w, len(uv))
    a, b, c = rng.uniform(-2, 2, 3)
    U, V = texel_grid(h, w)
    out = r.interpolate(a * uv[:, 0] + b * uv[:, 1] + c)
    assert out.shape == (h, w) and out.dtype == np.float64
    np.testing.assert_allclose(out, a * U + b * V + c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.weights.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-12)
    assert r.weights.data.min() >= -1e-12


def test_rasterizer_matches_brute_force_on_unwelded_mesh():
    """Discontinuous per-vertex values (unwelded): every texel must take the barycentrics of a
    triangle that contains it, and exactly those of the unique one where unambiguous."""
    rng = np.random.default_rng(14)
    uv, faces = unweld(*grid_mesh(7, 5, rng))
    h, w = 40, 56
    r = UVRasterizer(uv, faces, h, w)
    values = rng.standard_normal(len(uv))
    out = r.interpolate(values).ravel()
    hits = brute_force_barycentrics(uv, faces, h, w)
    assert all(hits)
    for t, cands in enumerate(hits):
        options = [bary @ values[faces[fi]] for fi, bary in cands]
        assert min(abs(out[t] - o) for o in options) < 1e-12
        if len(cands) == 1:
            row = r.weights.getrow(t)
            np.testing.assert_array_equal(np.sort(row.indices), np.sort(faces[cands[0][0]]))


def test_rasterizer_batch_matches_loop():
    rng = np.random.default_rng(15)
    uv, faces = grid_mesh(12, 9, rng)
    r = UVRasterizer(uv, faces, 33, 27)
    values = rng.standard_normal((4, len(uv)))
    out = r.interpolate(values)
    assert out.shape == (4, 33, 27)
    for i in range(4):
        np.testing.assert_array_equal(out[i], r.interpolate(values[i]))
    with pytest.raises(SwishbenchError, match="values"):
        r.interpolate(values[:, :-1])


def test_rasterizer_uv_gap_nearest_triangle():
    rng = np.random.default_rng(16)
    uv, faces = grid_mesh(10, 8, rng)
    centroid = uv[faces].mean(1)
    hole = (np.abs(centroid[:, 0] - 0.5) < 0.2) & (np.abs(centroid[:, 1] - 0.4) < 0.15)
    drop = hole | (rng.random(len(faces)) < 0.05)
    uv_k, faces_k = unweld(uv, faces[~drop])
    h, w = 36, 44
    r = UVRasterizer(uv_k, faces_k, h, w)
    assert r.uncovered > 0 and r.uncovered == (~r.covered).sum()
    out = r.interpolate(rng.standard_normal(len(uv_k)))
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(np.asarray(r.weights.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-12)
    assert r.weights.data.min() >= -1e-12
    # the point each uncovered texel samples is the closest point of the mesh (brute force)
    px = r.interpolate(uv_k[:, 0] * w - 0.5)[~r.covered]
    py = r.interpolate(uv_k[:, 1] * h - 0.5)[~r.covered]
    U, V = texel_grid(h, w)
    qx, qy = (U * w - 0.5)[~r.covered], (V * h - 0.5)[~r.covered]
    tri = np.stack([uv_k[:, 0] * w - 0.5, uv_k[:, 1] * h - 0.5], 1)[faces_k]
    a = tri.reshape(-1, 2)
    e = np.roll(tri, -1, axis=1).reshape(-1, 2) - a
    q = np.stack([qx, qy], 1)[:, None, :]
    t = np.clip(np.sum((q - a) * e, -1) / np.sum(e * e, -1), 0, 1)
    dmin = np.sqrt(np.sum((a + t[..., None] * e - q) ** 2, -1)).min(1)
    np.testing.assert_allclose(np.hypot(px - qx, py - qy), dmin, rtol=0, atol=1e-9)


def test_rasterizer_overlapping_uvs_counted():
    rng = np.random.default_rng(17)
    uv, faces = grid_mesh(6, 6, rng)
    both = np.concatenate([faces, faces[:, ::-1]])   # mirrored UV shell: every texel twice
    r = UVRasterizer(uv, both, 20, 24)
    assert r.overlapped > 0 and r.uncovered == 0
    np.testing.assert_allclose(np.asarray(r.weights.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-12)


def test_rasterizer_degenerate_triangle_ignored():
    rng = np.random.default_rng(18)
    uv, faces = grid_mesh(5, 5, rng)
    faces = np.concatenate([faces, [[0, 0, 1]], [[2, 3, 3]]])
    r = UVRasterizer(uv, faces, 16, 16)
    a, b = rng.uniform(-1, 1, 2)
    U, V = texel_grid(16, 16)
    np.testing.assert_allclose(r.interpolate(a * uv[:, 0] + b * uv[:, 1]), a * U + b * V, atol=1e-12)


def _bad(case, uv, faces):
    uv, faces = uv.copy(), faces.copy()
    if case == "nan_uv":
        uv[3, 1] = np.nan
    elif case == "uv_outside":
        uv[5, 0] = 1.5
    elif case == "uv_negative":
        uv[5, 1] = -0.01
    elif case == "uv_shape":
        uv = np.concatenate([uv, uv[:, :1]], 1)
    elif case == "face_high":
        faces[2, 1] = len(uv)
    elif case == "face_negative":
        faces[0, 0] = -1
    elif case == "face_float":
        faces = faces.astype(np.float64)
    elif case == "face_shape":
        faces = faces[:, :2]
    return uv, faces


@pytest.mark.parametrize("case,name", [
    ("nan_uv", "uv"), ("uv_outside", r"uv .*\[0, 1\]"), ("uv_negative", r"uv .*\[0, 1\]"), ("uv_shape", "uv"),
    ("face_high", r"faces .*valid range"), ("face_negative", r"faces .*valid range"),
    ("face_float", "faces"), ("face_shape", "faces"),
])
def test_rasterizer_bad_inputs(case, name):
    rng = np.random.default_rng(19)
    uv, faces = grid_mesh(4, 4, rng)
    uv_b, faces_b = _bad(case, uv, faces)
    with pytest.raises(SwishbenchError, match=name):
        UVRasterizer(uv_b, faces_b, 8, 8)


@pytest.mark.parametrize("hw,name", [((0, 8), "height"), ((8, -1), "width"), ((8.0, 8), "height")])
def test_rasterizer_bad_size(hw, name):
    uv, faces = grid_mesh(4, 4, np.random.default_rng(20))
    with pytest.raises(SwishbenchError, match=name):
        UVRasterizer(uv, faces, *hw)


def test_rasterizer_overlap_prefers_most_central_triangle():
    """Overlapping shells: a texel takes the triangle whose smallest barycentric is largest."""
    rng = np.random.default_rng(21)
    h = w = 16
    c = np.array([(rng.integers(4, 12) + 0.5) / w, (rng.integers(4, 12) + 0.5) / h])   # a texel centre
    small = c + np.array([[-2.0, -1.5], [2.5, -1.0], [0.0, 2.5]]) / w   # contains c well inside
    small += (c - small.mean(0))                                       # centroid exactly on c
    uv = np.concatenate([[[0, 0], [1, 0], [1, 1], [0, 1]], small])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    r = UVRasterizer(uv, faces, h, w)
    values = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]) + rng.uniform(0.1, 1.0)
    out = r.interpolate(values)
    i, j = int(c[1] * h), int(c[0] * w)
    assert out[i, j] == pytest.approx(values[4], abs=1e-12)
    assert r.overlapped >= 1


def test_without_pyfftw_auto_falls_back_to_numpy(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pyfftw", None)   # makes `import pyfftw` raise ImportError
    assert fft_backend_name("auto").startswith("numpy")
    field = np.random.default_rng(22).standard_normal((12, 18))
    for a, b in zip(spectral_gradient(field, backend="auto"), spectral_gradient(field, backend="numpy")):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(SwishbenchError, match="pyfftw"):
        spectral_gradient(field, backend="pyfftw")


@pytest.mark.parametrize("backend", ["numpy"] + (["pyfftw"] if HAVE_PYFFTW else []))
@pytest.mark.parametrize("shape", [(1, 1), (2, 3), (7, 4), (3, 33, 20), (2, 64, 64)])
def test_the_mirrored_derivative_equals_the_explicit_extensions(backend, shape):
    """The mirrored axes' derivative (DCT-II, sine series, DST-III) is the spectral derivative
    of the half-sample symmetric extension to length 2N, built and differentiated by rfft."""
    seed = np.random.SeedSequence().entropy  # fresh inputs, the seed in any failure
    f = np.random.default_rng(seed).normal(size=shape)

    def extended(f, axis):
        n = f.shape[axis]
        g = np.concatenate([f, np.flip(f, axis=axis)], axis=axis)
        mult = 1j * np.pi * np.arange(n + 1)
        mult[-1] = 0.0  # the extension's Nyquist mode
        k = [1] * f.ndim
        k[axis] = -1
        d = np.fft.irfft(np.fft.rfft(g, axis=axis) * mult.reshape(k), n=2 * n, axis=axis)
        return np.take(d, np.arange(n), axis=axis)

    gu, gv = spectral_gradient(f, periodic_u=False, backend=backend)
    for got, axis in ((gu, -1), (gv, -2)):
        want = extended(f, axis)
        scale = max(np.abs(want).max(), 1.0)
        assert np.abs(got - want).max() <= 1e-12 * scale, (seed, axis, np.abs(got - want).max())


def _former_tangent_normals(height, su, sv, periodic_u, dtype):
    """tangent_normals' normalisation as it was written before it went in place."""
    gu, gv = spectral_gradient(height, periodic_u, "numpy")
    gx, gy = -gu / su, -gv / sv
    m = np.maximum(np.maximum(np.abs(gx), np.abs(gy)), 1.0)
    gx, gy, gz = gx / m, gy / m, 1.0 / m
    norm = np.sqrt(gx * gx + gy * gy + gz * gz)
    clipped = np.clip(np.stack([gx / norm, gy / norm], axis=-1), -1.0, 1.0)
    # float16: the bake rounded its float32 maps to float16 (BatchResult.maps)
    return clipped.astype(np.float32).astype(np.float16) if dtype == np.float16 else clipped.astype(dtype)


@pytest.mark.parametrize("path", ["numpy", "numba"])
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("shape, height_scale", [((24, 20), 1e-3), ((3, 17, 9), 1.0), ((2, 16, 16), 1e6)])
def test_the_normalisation_keeps_the_former_bits(dtype, shape, height_scale, path, monkeypatch):
    """Bit for bit, for scalar and per-texel scales, gentle and overflowing slopes (1e6 m of
    height: the max-scaling and the clip both matter), on the in-place numpy path and the
    compiled one (kernels/numba_normalmap.py)."""
    from swishbench import kernels

    if path == "numba":
        pytest.importorskip("numba")
        assert kernels.compiled("numba_normalmap") is not None
    else:
        monkeypatch.setitem(kernels._loaded, "numba_normalmap", None)
    seed = np.random.SeedSequence().entropy
    rng = np.random.default_rng(seed)
    h = rng.normal(size=shape) * height_scale
    for su, sv in ((0.5, 0.7), (rng.uniform(0.2, 2.0, shape[-2:]), rng.uniform(0.2, 2.0, (shape[-2], 1)))):
        for periodic_u in (True, False):
            want = _former_tangent_normals(h, su, sv, periodic_u, dtype)
            got = tangent_normals(h, su, sv, periodic_u, backend="numpy", dtype=dtype)
            assert got.dtype == want.dtype and got.shape == want.shape
            assert np.array_equal(got, want), (seed, periodic_u, np.abs(got.astype(float) - want).max())
    assert np.abs(want).max() > (0.5 if height_scale >= 1 else 1e-3)  # not flat; steep where meant to be


@pytest.mark.skipif(not HAVE_PYFFTW, reason="pyfftw not installed")
def test_pyfftw_transforms_of_one_shape_along_two_axes_do_not_share_a_plan():
    """pyFFTW's interface cache keys on hash(axes), and hash(-1) == hash(-2): given negative
    axes, a square array's rfft along -2 then -1 came back with the first one's plan."""
    from swishbench.pipeline.bake.normalmap import _transforms, fft2

    rfft, irfft, _, _ = _transforms("pyfftw", 1)
    a = np.random.default_rng().normal(size=(3, 12, 12))
    for axis in (-2, -1, -2, 1, 2):
        np.testing.assert_allclose(rfft(a, 12, axis), np.fft.rfft(a, axis=axis), rtol=0, atol=1e-12)
        np.testing.assert_allclose(irfft(np.fft.rfft(a, axis=axis), 12, axis), a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fft2(a, "pyfftw"), np.fft.fft2(a), rtol=0, atol=1e-11)


def test_the_compiled_float16_cast_is_numpys_for_every_kind_of_value():
    """kernels/numba_normalmap.half_bits against numpy's float32 -> float16 cast, bit for bit:
    random bit patterns over all of float32 (NaN payloads, infinities, overflow, subnormal halves,
    zeros of both signs), values in [-1, 1] and near zero, and every float32 of 16 chosen low
    halves (the ties and sticky bits of both roundings) under each of the 65536 high halves."""
    numba_normalmap = pytest.importorskip("swishbench.kernels.numba_normalmap")
    rng = np.random.default_rng()
    high = np.arange(2 ** 16, dtype=np.uint32) << np.uint32(16)
    low = np.array([0, 1, 0x7FF, 0x800, 0xFFF, 0x1000, 0x1001, 0x1FFF, 0x2000, 0x3000, 0x5000, 0x7FFF,
                    0x8000, 0x9000, 0xF000, 0xFFFF], dtype=np.uint32)
    cases = [rng.integers(0, 2 ** 32, 1_000_000, dtype=np.uint64).astype(np.uint32).view(np.float32),
             rng.uniform(-1.0, 1.0, 200_000).astype(np.float32),
             (rng.uniform(-1.0, 1.0, 200_000) * 1e-4).astype(np.float32),
             (high[:, None] | low[None, :]).ravel().view(np.float32)]
    for values in cases:
        got = np.full(values.size, 0xFFFF, dtype=np.uint16)  # poisoned: a NaN's bits
        numba_normalmap.half_bits(values, got)
        with np.errstate(all="ignore"):
            want = values.astype(np.float16).view(np.uint16)
        assert np.array_equal(got, want), (values[got != want][:5], got[got != want][:5], want[got != want][:5])
