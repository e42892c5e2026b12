"""Tangent-space normal maps (BC5-style X,Y) from per-vertex detail heights.

Pipeline: per-vertex detail height [m] on an unwelded, UV-carrying mesh
-> :class:`UVRasterizer` (barycentric interpolation to texel centres)
-> :func:`tangent_normals` (spectral gradient, divided by the UV stretch, normalised).

Texel conventions: a map has shape (H, W); texel (row i, col j) has its centre at
u = (j + 0.5) / W, v = (i + 0.5) / H.  Columns run along u (axis -1), rows along v
(axis -2), and **row 0 is v near 0** (no vertical flip; an image viewer showing row 0
at the top shows v = 0 at the top).  X is the +u tangent component, Y the +v
component; an engine whose bitangent points along -v must negate Y.

FFT backends: ``numpy.fft`` (pocketfft, always present) or pyFFTW.  pyFFTW itself is
BSD-licensed but bundles/links FFTW, which is GPL-2.0-or-later, so it is an optional
dependency imported lazily; ``numpy.fft`` is the fallback and both agree to ~1e-12.
"""

from __future__ import annotations

import os

import numpy as np
import scipy.sparse as sp

from swishbench import kernels
from swishbench.errors import SwishbenchError
from swishbench.kernels.numpy_mesh import angular_error_deg  # noqa: F401 (re-exported)

__all__ = ["UVRasterizer", "spectral_gradient", "finite_difference_gradient", "tangent_normals",
           "angular_error_deg", "enable_fft_cache", "fft_backend_name", "fft2", "radial_power_spectrum"]

_UV_EPS = 1e-6          # tolerance on uv outside [0, 1]
_INSIDE_EPS = 1e-12     # barycentric tolerance for "texel centre inside triangle"
_CHUNK = 1 << 19        # candidate (triangle, texel) pairs per vectorised chunk


class UVRasterizer:
    """Barycentric rasteriser from per-vertex values to an (H, W) texel grid in UV space.

    uv: (M, 2) floats in [0, 1] (u = column direction, v = row direction, row 0 = v near 0).
    faces: (F, 3) vertex indices into uv.  height, width: map size in texels.

    Attributes: ``weights`` (H*W, M) CSR, rows sum to 1; ``covered`` (H, W) bool, texel
    centre inside some UV triangle; ``uncovered`` (int) texels outside every triangle,
    which take the nearest triangle's clamped barycentrics (closest point, searched among
    KD-tree candidates); ``overlapped`` (int) texels strictly inside two or more triangles
    (overlapping/mirrored UVs; the triangle holding the texel most centrally wins).
    """

    def __init__(self, uv, faces, height: int, width: int):
        for name, val in (("height", height), ("width", width)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
                raise SwishbenchError(f"{name} must be a positive integer number of texels, got {val!r}")
        uv = np.asarray(uv)
        if uv.ndim != 2 or uv.shape[1] != 2 or uv.shape[0] < 3 or not np.issubdtype(uv.dtype, np.number):
            raise SwishbenchError(f"uv must be a numeric (M, 2) array with M >= 3, got shape {uv.shape}")
        uv = uv.astype(np.float64)
        if not np.all(np.isfinite(uv)):
            bad = int(np.sum(~np.isfinite(uv)))
            raise SwishbenchError(f"uv has {bad} non-finite entries; valid range is [0, 1]")
        if uv.min() < -_UV_EPS or uv.max() > 1.0 + _UV_EPS:
            raise SwishbenchError(f"uv must lie in [0, 1] (tolerance {_UV_EPS:g}), "
                                  f"got [{uv.min():g}, {uv.max():g}]")
        faces = np.asarray(faces)
        if (faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1
                or not np.issubdtype(faces.dtype, np.integer)):
            raise SwishbenchError(f"faces must be an integer (F, 3) array with F >= 1, "
                                  f"got {faces.dtype} {faces.shape}")
        m = uv.shape[0]
        if faces.min() < 0 or faces.max() >= m:
            raise SwishbenchError(f"faces index range is [{faces.min()}, {faces.max()}]; "
                                  f"valid range is [0, {m - 1}]")
        self.height, self.width, self.num_vertices = int(height), int(width), m
        faces = faces.astype(np.int64)
        n_tex = self.height * self.width
        # texel coordinates: texel (i, j) centre sits at integer point (x=j, y=i)
        p = np.stack([uv[:, 0] * self.width - 0.5, uv[:, 1] * self.height - 0.5], axis=1)
        tri = p[faces]                                                  # (F, 3, 2)
        best_score = np.full(n_tex, -np.inf)
        best_face = np.zeros(n_tex, np.int64)
        best_bary = np.zeros((n_tex, 3))
        strict_hits = np.zeros(n_tex, np.int64)
        lo = np.ceil(tri.min(axis=1)).astype(np.int64)
        hi = np.floor(tri.max(axis=1)).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, [self.width - 1, self.height - 1])
        nx, ny = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
        count = nx * ny
        area2 = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
                 - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
        count[np.abs(area2) < 1e-10] = 0                                # degenerate in UV: covers nothing
        csum = np.cumsum(count)
        start = 0
        while start < len(faces):                                       # chunks of ~_CHUNK candidates
            base = csum[start - 1] if start else 0
            stop = max(int(np.searchsorted(csum, base + _CHUNK, side="right")), start + 1)
            fi = np.arange(start, stop)[count[start:stop] > 0]
            start = stop
            if fi.size == 0:
                continue
            c = count[fi]
            f = np.repeat(fi, c)
            local = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
            nxf = nx[f]
            x = (lo[f, 0] + local % nxf).astype(np.float64)
            y = (lo[f, 1] + local // nxf).astype(np.float64)
            t = tri[f]
            x2, y2 = t[:, 2, 0], t[:, 2, 1]
            d = (t[:, 1, 1] - y2) * (t[:, 0, 0] - x2) + (x2 - t[:, 1, 0]) * (t[:, 0, 1] - y2)
            l0 = ((t[:, 1, 1] - y2) * (x - x2) + (x2 - t[:, 1, 0]) * (y - y2)) / d
            l1 = ((y2 - t[:, 0, 1]) * (x - x2) + (t[:, 0, 0] - x2) * (y - y2)) / d
            bary = np.stack([l0, l1, 1.0 - l0 - l1], axis=1)
            score = bary.min(axis=1)
            keep = score >= -_INSIDE_EPS
            texel = (y.astype(np.int64) * self.width + x.astype(np.int64))[keep]
            f, bary, score = f[keep], bary[keep], score[keep]
            strict_hits += np.bincount(texel[score > 1e-9], minlength=n_tex)
            order = np.lexsort((-score, texel))                         # best candidate first per texel
            texel, first = np.unique(texel[order], return_index=True)
            sel = order[first]
            better = score[sel] > best_score[texel]
            texel, sel = texel[better], sel[better]
            best_score[texel], best_face[texel], best_bary[texel] = score[sel], f[sel], bary[sel]
        covered = np.isfinite(best_score)
        self.covered = covered.reshape(self.height, self.width)
        self.uncovered = int(n_tex - covered.sum())
        self.overlapped = int(np.sum(strict_hits >= 2))
        if self.uncovered:
            miss = np.flatnonzero(~covered)
            q = np.stack([miss % self.width, miss // self.width], axis=1).astype(np.float64)
            best_face[miss], best_bary[miss] = _nearest_clamped(tri, q)
        rows = np.repeat(np.arange(n_tex), 3)
        self.weights = sp.csr_matrix((best_bary.ravel(), (rows, faces[best_face].ravel())), shape=(n_tex, m))
        self.weights.sum_duplicates()

    def interpolate(self, values) -> np.ndarray:
        """values (M,) or (B, M) per-vertex -> (H, W) or (B, H, W) float64 texel values."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim not in (1, 2) or values.shape[-1] != self.num_vertices:
            m = self.num_vertices
            raise SwishbenchError(f"values must have shape ({m},) or (B, {m}), "
                                  f"got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise SwishbenchError("values has non-finite entries")
        if values.ndim == 1:
            return (self.weights @ values).reshape(self.height, self.width)
        out = self.weights @ values.T                                   # (H*W, B)
        return np.ascontiguousarray(out.T).reshape(len(values), self.height, self.width)


def _nearest_clamped(tri, q, k=12, block=65536):
    """Closest point on the nearest triangle edge for each query point -> (face, bary).

    Edges are sampled every <= 2 texels into a KD-tree, so the true nearest edge is among
    the k candidates unless more than k samples lie within ~1 texel of the nearest one.
    """
    from scipy.spatial import cKDTree

    a = tri.reshape(-1, 2)                                              # edge 3f+l: vertex l -> l+1
    e = np.roll(tri, -1, axis=1).reshape(-1, 2) - a
    length = np.sqrt(np.sum(e * e, -1))
    spacing = max(2.0, length.sum() / 4e6)
    ns = np.maximum(np.ceil(length / spacing), 1).astype(np.int64) + 1   # samples/edge incl. ends
    owner = np.repeat(np.arange(len(a)), ns)
    t = (np.arange(ns.sum()) - np.repeat(np.cumsum(ns) - ns, ns)) / np.repeat(ns - 1, ns)
    pts = a[owner] + t[:, None] * e[owner]
    k = min(k, len(pts))
    _, idx = cKDTree(pts).query(q, k=k)
    idx = idx.reshape(len(q), k)
    faces_out = np.empty(len(q), np.int64)
    bary_out = np.zeros((len(q), 3))
    for s in range(0, len(q), block):
        cand = owner[idx[s:s + block]]                                  # (P, k) edge ids
        pq = q[s:s + block, None, :]
        ac, ec = a[cand], e[cand]
        tt = np.clip(np.sum((pq - ac) * ec, -1) / np.maximum(np.sum(ec * ec, -1), 1e-300), 0.0, 1.0)
        d2 = np.sum((ac + tt[..., None] * ec - pq) ** 2, -1)
        r = np.arange(len(cand))
        j = d2.argmin(axis=1)
        edge, t_best = cand[r, j], tt[r, j]
        f, l = np.divmod(edge, 3)
        bary = np.zeros((len(cand), 3))
        bary[r, l] = 1.0 - t_best
        bary[r, (l + 1) % 3] += t_best
        faces_out[s:s + block], bary_out[s:s + block] = f, bary
    return faces_out, bary_out


def _resolve_backend(backend):
    if backend not in ("auto", "numpy", "pyfftw"):
        raise SwishbenchError(f"backend must be 'auto', 'numpy' or 'pyfftw', got {backend!r}")
    if backend == "numpy":
        return "numpy"
    try:
        import pyfftw  # noqa: F401  (GPL FFTW inside; optional)
    except ImportError:
        if backend == "pyfftw":
            raise SwishbenchError("backend 'pyfftw' requested but pyfftw is not installed "
                                  "(pip install pyfftw, or use backend='numpy')") from None
        return "numpy"
    return "pyfftw"


def _threads():
    try:
        return max(1, min(16, len(os.sched_getaffinity(0))))
    except AttributeError:
        return max(1, min(16, os.cpu_count() or 1))


def fft_backend_name(backend: str = "auto") -> str:
    """The FFT library that ``backend`` resolves to, for reports, e.g. 'pyfftw 0.15.1 (8 threads)'."""
    if _resolve_backend(backend) == "numpy":
        return f"numpy.fft {np.__version__} (pocketfft)"
    import pyfftw
    return f"pyfftw {pyfftw.__version__} ({_threads()} threads)"


def enable_fft_cache(backend: str = "auto") -> None:
    """Turn on pyFFTW's plan cache (where ``backend`` is pyFFTW) from this thread. Call it
    from a thread that outlives the FFTs (the bake's solver thread): the cache's eviction
    thread ends with the thread that first enabled it, and a pool worker's ends with its pool."""
    if _resolve_backend(backend) == "pyfftw":
        import pyfftw.interfaces.cache
        pyfftw.interfaces.cache.enable()


def _transforms(backend, threads: int | None = None):
    """(rfft, irfft, dct, dst) on ``threads`` (default: every core for pyFFTW, one for numpy):
    the FFTs of ``backend``; the DCT-II / DST-III always scipy.fft's (pocketfft, BSD): pyFFTW's
    scipy interface had no edge there in a check on one thread, and its plan cache keys on
    ``hash(axes)``, where ``hash(-1) == hash(-2)`` in CPython, so one shape's transforms along
    axes -1 and -2 shared a plan (wrong results: tests/test_normalmap.py). pyFFTW is given
    non-negative axes for that reason."""
    import scipy.fft

    on_numpy = _resolve_backend(backend) == "numpy"
    nt = 1 if on_numpy else threads or _threads()
    dct = lambda a, axis: scipy.fft.dct(a, type=2, axis=axis, workers=nt)  # noqa: E731
    dst = lambda a, axis: scipy.fft.dst(a, type=3, axis=axis, workers=nt)  # noqa: E731
    if on_numpy:
        return np.fft.rfft, np.fft.irfft, dct, dst
    import pyfftw.interfaces.numpy_fft as pf
    enable_fft_cache(backend)  # a no-op once on
    return (lambda a, n, axis: pf.rfft(a, n=n, axis=axis % a.ndim, threads=nt),
            lambda a, n, axis: pf.irfft(a, n=n, axis=axis % a.ndim, threads=nt), dct, dst)


def fft2(a, backend: str = "auto"):
    """2-D FFT over the last two axes with the chosen backend (pyFFTW or numpy.fft)."""
    if _resolve_backend(backend) == "numpy":
        return np.fft.fft2(a)
    import pyfftw.interfaces.numpy_fft as pf
    enable_fft_cache(backend)
    return pf.fft2(a, axes=(a.ndim - 2, a.ndim - 1), threads=_threads())  # non-negative: see _transforms


def radial_power_spectrum(field, bins: int = 16, backend: str = "auto"):
    """Radially averaged power spectrum of (..., H, W) fields, averaged over leading axes.

    Returns frequency [cycles/texel] at bin centres (bins,), mean |F|^2 / (H W) per bin
    (bins,), and the number of frequencies in each bin (bins,).
    """
    field = np.asarray(field, dtype=np.float64)
    h, w = field.shape[-2:]
    power = np.abs(fft2(field, backend)) ** 2 / (h * w)
    power = power.reshape(-1, h, w).mean(axis=0)
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    radius = np.hypot(fx, fy)
    edges = np.linspace(0.0, 0.5 * np.sqrt(2.0), bins + 1)
    which = np.clip(np.digitize(radius.ravel(), edges) - 1, 0, bins - 1)
    total = np.bincount(which, weights=power.ravel(), minlength=bins)
    count = np.bincount(which, minlength=bins)
    return 0.5 * (edges[:-1] + edges[1:]), total / np.maximum(count, 1), count


def _spectral_d(f, axis, periodic, fft):
    """d/dx over a unit interval along axis: periodic (period 1), or the derivative of the
    half-sample symmetric extension (period 2) without building it: a DCT-II gives the
    extension's cosine series, its derivative is a sine series, and a DST-III sums it at the
    samples. Both keep the highest mode out (no odd partner)."""
    rfft, irfft, dct, dst = fft
    n = f.shape[axis]
    shape = [1] * f.ndim
    shape[axis] = -1
    if periodic:
        mult = 2j * np.pi * np.arange(n // 2 + 1)
        if n % 2 == 0:
            mult[-1] = 0.0                                              # Nyquist mode has no odd partner
        return irfft(rfft(f, n=n, axis=axis) * mult.reshape(shape), n=n, axis=axis)
    # f(x_j) = (c_0 + 2 sum_k c_k cos(pi k x_j)) / 2n at x_j = (j + 1/2) / n with c = DCT-II(f),
    # so f'(x_j) = 2 sum_{k=1}^{n-1} (-pi k c_k) sin(pi k x_j) / 2n = DST-III(s)_j / 2n with
    # s_{k-1} = -pi k c_k and s_{n-1} = 0 (mode n, the extension's Nyquist).
    c = dct(f, axis)
    s = np.empty_like(c)
    head = [slice(None)] * f.ndim
    tail = list(head)
    head[axis], tail[axis] = slice(0, n - 1), slice(1, n)
    np.multiply(np.asarray(c)[tuple(tail)], (-np.pi * np.arange(1, n)).reshape(shape), out=s[tuple(head)])
    head[axis] = slice(n - 1, n)
    s[tuple(head)] = 0.0
    return dst(s, axis) / (2 * n)


def _check_field(field, name="field"):
    field = np.asarray(field)
    if field.ndim < 2 or not np.issubdtype(field.dtype, np.number) or np.iscomplexobj(field):
        raise SwishbenchError(f"{name} must be a real (H, W) or (B, H, W) array, "
                              f"got {field.dtype} {field.shape}")
    field = field.astype(np.float64)
    if not np.all(np.isfinite(field)):
        raise SwishbenchError(f"{name} has {int(np.sum(~np.isfinite(field)))} non-finite entries")
    return field


def spectral_gradient(field, periodic_u: bool = True, backend: str = "auto", threads: int | None = None):
    """Spectral (d/du, d/dv) of texel-centre samples over the unit UV square.

    field: (H, W) or (B, H, W).  Returns two float64 arrays of the same shape, per unit of u
    (axis -1) and per unit of v (axis -2).  u is periodic when ``periodic_u``, else treated
    like v: the spectral derivative of the half-sample symmetric extension to length 2N
    (through a DCT-II and a DST-III of length N).  The mirror forces d/dv -> 0 at the borders; fields with a non-zero
    normal derivative there show Gibbs ringing near the border.  backend: 'auto'|'numpy'|'pyfftw'.
    threads: pyFFTW's threads per transform (default: every core; 1 where the caller already
    runs one transform per core, as the bake's target pool does).
    """
    field = _check_field(field)
    fft = _transforms(backend, threads)
    return _spectral_d(field, -1, periodic_u, fft), _spectral_d(field, -2, False, fft)


def finite_difference_gradient(field, periodic_u: bool = True):
    """Second-order (d/du, d/dv), same shapes/units as :func:`spectral_gradient`, for validation.

    Central differences inside; periodic wrap along u when ``periodic_u``; second-order
    one-sided stencils at non-periodic borders (np.gradient, edge_order=2).
    """
    field = _check_field(field)
    h, w = field.shape[-2:]

    def d(axis, n):
        if n == 1:
            return np.zeros_like(field)
        return np.gradient(field, 1.0 / n, axis=axis, edge_order=2 if n >= 3 else 1)

    if periodic_u:
        du = (np.roll(field, -1, axis=-1) - np.roll(field, 1, axis=-1)) * (w / 2.0)
    else:
        du = d(-1, w)
    return du, d(-2, h)


def _check_scale(scale, name, hw):
    s = np.asarray(scale, dtype=np.float64)
    try:
        s = np.broadcast_to(s, hw)
    except ValueError:
        raise SwishbenchError(f"{name} must be a scalar or broadcastable to {hw}, "
                              f"got shape {s.shape}") from None
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise SwishbenchError(f"{name} [m per unit UV] must be finite and > 0, got min {np.nanmin(s)!r}")
    return s


def tangent_normals(height, scale_u, scale_v, periodic_u: bool = True, backend: str = "auto",
                    dtype=np.float32, threads: int | None = None):
    """Tangent-space XY normals of a detail height map.

    height: (H, W) or (B, H, W) [m].  scale_u, scale_v: scalars or arrays broadcastable to
    (H, W), metres of surface per unit of u / v.  Returns (..., H, W, 2) ``dtype``
    (float32 by default; float64 allowed for validation; float16, as the bake file stores
    them, rounded by way of float32): X, Y of
    normalize(-dh/dx, -dh/dy, 1) with dh/dx = (dh/du)/scale_u, dh/dy = (dh/dv)/scale_v.
    Components lie in [-1, 1]; computed overflow-safe so the result is never NaN.
    threads: pyFFTW's threads per transform (spectral_gradient).
    """
    if np.dtype(dtype) not in (np.float16, np.float32, np.float64):
        raise SwishbenchError(f"dtype must be float16, float32 or float64, got {dtype!r}")
    half = np.dtype(dtype) == np.float16
    height = _check_field(height, "height")
    hw = height.shape[-2:]
    su, sv = _check_scale(scale_u, "scale_u", hw), _check_scale(scale_v, "scale_v", hw)
    gx, gy = spectral_gradient(height, periodic_u, backend, threads)
    compiled = kernels.compiled("numba_normalmap")
    if compiled is not None:
        texels = hw[0] * hw[1]
        out = np.empty(gx.shape + (2,), dtype=dtype)
        tail = compiled.tangent_tail_half if half else compiled.tangent_tail
        tail(gx.reshape(-1, texels), gy.reshape(-1, texels), np.ascontiguousarray(su).ravel(),
             np.ascontiguousarray(sv).ravel(), (out.view(np.uint16) if half else out).reshape(-1, 2 * texels))
        return out
    if half:  # numpy's path: float32, then its cast
        dtype = np.float32
    # In place on the gradients (fresh arrays): the bake's target tasks spend most of their
    # time here, and each temporary is a pass over memory. The same operations in the same
    # order as -gu/su, max(|gx|, |gy|, 1), g/m, sqrt(gx^2 + gy^2 + gz^2), so the same bits.
    np.divide(gx, su, out=gx)
    np.negative(gx, out=gx)
    np.divide(gy, sv, out=gy)
    np.negative(gy, out=gy)
    m = np.abs(gx)
    np.maximum(m, np.abs(gy), out=m)
    np.maximum(m, 1.0, out=m)                                         # scale first: no overflow
    np.divide(gx, m, out=gx)
    np.divide(gy, m, out=gy)
    np.reciprocal(m, out=m)                                           # gz = 1 / m
    norm = gx * gx
    norm += gy * gy
    np.multiply(m, m, out=m)
    norm += m
    np.sqrt(norm, out=norm)
    out = np.empty(gx.shape + (2,), dtype=dtype)
    for k, g in enumerate((gx, gy)):
        np.divide(g, norm, out=g)
        np.clip(g, -1.0, 1.0, out=g)
        out[..., k] = g
    return out.astype(np.float16) if half else out
